"""A built wheel works outside the repository: the presets and the quadrotor mesh ship inside it.

The wheel is built by pip from a copy of the sources (so the checkout stays clean), unpacked into
an empty directory and imported from there by a fresh interpreter whose working directory has no
``presets/`` or ``static/``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHECK = """
import sys
from pathlib import Path
import cop_app
from cop_app.config import available_presets, data_dir, load_preset

root = Path(sys.argv[1]).resolve()
assert Path(cop_app.__file__).resolve().is_relative_to(root), cop_app.__file__
assert data_dir("presets").resolve() == root / "cop_app" / "presets", data_dir("presets")
print(" ".join(available_presets()))
print(load_preset("demo").trajectory.duration_s)
print((data_dir("static") / "quadrotor.glb").stat().st_size)
assert load_preset("crazyflie").vehicle.layout == "x", "the vehicle files ship in the wheel"
"""


def test_wheel_carries_presets_and_mesh_and_runs_outside_the_checkout(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("cop_app", "presets", "static", "vehicles"):
        shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp_path / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = dist.glob("cop_app-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        shipped_presets = sorted(p.name for p in (REPO / "presets").glob("*.toml"))
        assert {f"cop_app/presets/{n}" for n in shipped_presets} <= names
        assert "cop_app/static/quadrotor.glb" in names
        assert {"cop_app/vehicles/hummingbird.toml", "cop_app/vehicles/crazyflie.toml"} <= names
        site = tmp_path / "site"
        zf.extractall(site)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    run = subprocess.run(
        [sys.executable, "-c", CHECK, str(site)],
        cwd=elsewhere,
        env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    names_line, duration, glb_size = run.stdout.split("\n")[:3]
    assert names_line.split() == sorted(Path(n).stem for n in shipped_presets)
    assert float(duration) == 6.0
    assert int(glb_size) == (REPO / "static" / "quadrotor.glb").stat().st_size


def test_every_module_imports_and_every_package_ships() -> None:
    """Each module of the package imports, and every folder with an ``__init__.py`` is listed in
    pyproject's ``packages`` (setuptools' ``packages.find`` cannot coexist with the package-dir
    mapping that ships presets/, static/ and vehicles/ inside the wheel, so the list is explicit)."""
    import importlib
    import pkgutil
    import tomllib

    import cop_app

    names = [m.name for m in pkgutil.walk_packages(cop_app.__path__, "cop_app.")]
    for name in names:
        importlib.import_module(name)
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {
        "cop_app." + ".".join(p.parent.relative_to(REPO / "cop_app").parts)
        for p in (REPO / "cop_app").rglob("__init__.py")
        if p.parent != REPO / "cop_app"
    }
    assert folders <= listed, f"not shipped: {sorted(folders - listed)}"
    assert len(names) >= 30
