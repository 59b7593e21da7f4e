"""The quadrotor flying the selected trajectory: its pose at a time, and a playback thread.

The mesh (``static/quadrotor.glb``, body frame x forward, z up) is posed by the flown state,
position ``r`` [m] and quaternion ``q_wxyz`` body→world (viser's convention too), linearly
interpolated between samples (the quaternion renormalised). While :attr:`FlightAnimation.playing`,
a thread advances the time at :data:`ANIMATION_HZ` by the elapsed wall time times
:attr:`~FlightAnimation.speed`, looping over the flight, and calls ``on_tick(t_s)`` (the time slider).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import viser

from cop_app.config import data_dir

log = logging.getLogger(__name__)
GLB_PATH = data_dir("static") / "quadrotor.glb"
ANIMATION_HZ = 25.0


class FlightAnimation:
    """The quadrotor mesh of the shared scene and the clock that flies it.

    Attributes:
        quad: the mesh's scene node (hidden while there is no flight).
        time_s: the flight time shown [s]; ``playing``, ``speed`` (× real time): the playback.
        on_tick: called with the time [s] at every frame while playing.
    """

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self._lock = threading.RLock()
        self._anim: dict | None = None
        self.time_s = 0.0
        self.playing = True
        self.speed = 1.0
        self.on_tick = None
        """Called with the animation time [s] at every frame while playing (the time slider)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.quad = server.scene.add_glb(
            "/quadrotor", GLB_PATH.read_bytes(), visible=False, cast_shadow=False, receive_shadow=False
        )

    def fly(self, t: np.ndarray, r: np.ndarray, q_wxyz: np.ndarray) -> None:
        """Fly this flight: ``t`` (M,) s, ``r`` (M, 3) m, ``q_wxyz`` (M, 4) body→world; the time shown
        is kept (clipped to the new duration)."""
        with self._lock:
            self._anim = {"t": t, "r": r, "q": q_wxyz}
            self.time_s = min(self.time_s, float(t[-1]))
        self._pose(self.time_s)
        self.quad.visible = True

    def clear(self) -> None:
        """No flight: the quadrotor is hidden."""
        with self._lock:
            self._anim = None
        self.quad.visible = False

    @property
    def duration_s(self) -> float:
        with self._lock:
            return float(self._anim["t"][-1]) if self._anim else 0.0

    def set_time(self, t_s: float) -> None:
        """Show the quadrotor at time ``t_s`` [s] of the selected trajectory."""
        with self._lock:
            self.time_s = float(min(max(t_s, 0.0), self._anim["t"][-1] if self._anim else 0.0))
        self._pose(self.time_s)

    def _pose(self, t_s: float) -> None:
        with self._lock:
            anim = self._anim
        if anim is None:
            return
        t = anim["t"]
        k = int(np.clip(np.searchsorted(t, t_s, side="right") - 1, 0, len(t) - 2))
        w = float(np.clip((t_s - t[k]) / max(t[k + 1] - t[k], 1e-12), 0.0, 1.0))
        r = (1 - w) * anim["r"][k] + w * anim["r"][k + 1]
        q = (1 - w) * anim["q"][k] + w * anim["q"][k + 1]
        q = q / np.linalg.norm(q)
        with self.server.atomic():
            self.quad.position = tuple(r)
            self.quad.wxyz = tuple(q)

    def start(self) -> None:
        """Start the playback thread (ANIMATION_HZ)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cop-animation", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _run(self) -> None:
        period = 1.0 / ANIMATION_HZ
        last = time.monotonic()
        while not self._stop.wait(period):
            now = time.monotonic()
            dt, last = now - last, now
            if not self.playing or self.duration_s <= 0:
                continue
            with self._lock:
                self.time_s = (self.time_s + dt * self.speed) % max(self.duration_s, 1e-9)
                t_s = self.time_s
            self._pose(t_s)
            if self.on_tick is not None:
                try:
                    self.on_tick(t_s)
                except Exception:  # noqa: BLE001 - a closed client must not stop the animation
                    log.debug("the animation tick callback failed", exc_info=True)
