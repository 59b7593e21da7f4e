"""Build the quadrotor mesh ``static/quadrotor.glb`` shown in the COP Studio 3D view.

A small "+"-configuration quadrotor from trimesh primitives, in metres, body frame (x forward,
y left, z up), centred at the centre of mass. Rotor numbering follows ``cop_app.core.model``: 1 front
(+x, red so the heading is visible), 2 left (+y), 3 back (-x), 4 right (-y).

Parts: a central body box 0.08 x 0.08 x 0.03 m, two crossed arms of length 2 x 0.17 m along x and
y, a motor hub at the end of each arm, and four rotor discs (radius 0.06 m, height 0.005 m)
centred at (±0.17, 0, 0.02) and (0, ±0.17, 0.02) m. The bounding box therefore spans ±0.23 m in
x and y. Each part carries its own PBR material (glTF ``baseColorFactor``).

The output is deterministic (fixed primitives, no randomness, no timestamps). Run from anywhere:

    python scripts/make_quadrotor_mesh.py [output.glb]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUTPUT = REPO_ROOT / "static" / "quadrotor.glb"

ARM_LENGTH_M = 0.17
"""Rotor centre distance from the centre of mass [m] (the model's ``ell``)."""
ROTOR_RADIUS_M = 0.06
ROTOR_HEIGHT_M = 0.005
ROTOR_Z_M = 0.02
BODY_EXTENTS_M = (0.08, 0.08, 0.03)
ARM_WIDTH_M = 0.014
ARM_HEIGHT_M = 0.01
HUB_RADIUS_M = 0.012
SECTIONS = 32
"""Facets per cylinder: round enough at viewer scale, keeps the file at a few tens of KB."""

LIGHT_GREY = (200, 200, 205, 255)
DARK_GREY = (60, 60, 65, 255)
HUB_GREY = (110, 110, 115, 255)
RED = (220, 30, 30, 255)


def _material(rgba: tuple[int, int, int, int], name: str) -> trimesh.visual.material.PBRMaterial:
    return trimesh.visual.material.PBRMaterial(
        name=name, baseColorFactor=np.array(rgba, dtype=np.uint8), metallicFactor=0.1, roughnessFactor=0.6
    )


def _painted(mesh: trimesh.Trimesh, rgba: tuple[int, int, int, int], name: str) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.TextureVisuals(material=_material(rgba, name))
    return mesh


def _translated(mesh: trimesh.Trimesh, xyz: tuple[float, float, float]) -> trimesh.Trimesh:
    mesh.apply_translation(np.asarray(xyz, dtype=float))
    return mesh


def build_quadrotor_scene() -> trimesh.Scene:
    """The quadrotor as a trimesh Scene of named parts, body frame (x forward, z up) [m]."""
    scene = trimesh.Scene()
    scene.add_geometry(_painted(trimesh.creation.box(extents=BODY_EXTENTS_M), LIGHT_GREY, "frame"), geom_name="body")
    span = 2.0 * ARM_LENGTH_M
    scene.add_geometry(
        _painted(trimesh.creation.box(extents=(span, ARM_WIDTH_M, ARM_HEIGHT_M)), LIGHT_GREY, "frame"),
        geom_name="arm_x",
    )
    scene.add_geometry(
        _painted(trimesh.creation.box(extents=(ARM_WIDTH_M, span, ARM_HEIGHT_M)), LIGHT_GREY, "frame"),
        geom_name="arm_y",
    )
    rotors = (
        ("front", (ARM_LENGTH_M, 0.0), RED),
        ("left", (0.0, ARM_LENGTH_M), DARK_GREY),
        ("back", (-ARM_LENGTH_M, 0.0), DARK_GREY),
        ("right", (0.0, -ARM_LENGTH_M), DARK_GREY),
    )
    hub_height = ROTOR_Z_M - ROTOR_HEIGHT_M / 2.0  # from the arm's centre plane up to the disc
    for i, (name, (x, y), color) in enumerate(rotors, start=1):
        hub = trimesh.creation.cylinder(radius=HUB_RADIUS_M, height=hub_height, sections=SECTIONS // 2)
        scene.add_geometry(
            _painted(_translated(hub, (x, y, hub_height / 2.0)), HUB_GREY, "hub"), geom_name=f"hub_{i}_{name}"
        )
        disc = trimesh.creation.cylinder(radius=ROTOR_RADIUS_M, height=ROTOR_HEIGHT_M, sections=SECTIONS)
        scene.add_geometry(
            _painted(_translated(disc, (x, y, ROTOR_Z_M)), color, f"rotor_{name}"), geom_name=f"rotor_{i}_{name}"
        )
    return scene


def export_glb(scene: trimesh.Scene) -> bytes:
    """Binary glTF of ``scene``."""
    return scene.export(file_type="glb")


def main(argv: list[str] | None = None) -> int:
    """Write the mesh to ``argv[0]`` or ``static/quadrotor.glb`` under the repository root."""
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else DEFAULT_OUTPUT
    out.parent.mkdir(parents=True, exist_ok=True)
    data = export_glb(build_quadrotor_scene())
    out.write_bytes(data)
    sys.stdout.write(f"wrote {out} ({len(data)} bytes)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
