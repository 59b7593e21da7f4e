"""COP Studio's web dashboard: ``serve()`` (blocking, ``cop-app serve``) and ``build_app()`` (tests).

Layout (all elements on ``server.gui``/``server.scene``, shared by every browser tab):

* control panel (left): *Status* (status line, progress, the selected trajectory) and four tabs,
  **Plan** (preset, target, Plan/Cancel, stage progress, payoff table), **Pareto** (weights on
  the simplex, ρ, Compute point, the computed points), **View** (animation, overlays, which
  trajectories are drawn and compared), **Export** (sampled or polynomial CSV), **About** (how to
  read it, the paper);
* plots window (right): Pareto scatter, tracking and estimation box plots, convergence;
* the 3-D scene: every trajectory, the quadrotor flying the selected one, its sensitivity tube,
  λ_min colouring and perturbed flights.

One drawing thread redraws the parts of the page that the :class:`~cop_app.app.controller.Studio`
reports as changed (coalesced, so a burst of progress messages costs one redraw).

Start-up order: the address is checked and the port bound first (:func:`check_bind`: a bad host
or port, or a port in use, fails in well under a second, before any worker starts or the store
is opened), then the web server is started and guarded (:mod:`cop_app.app.access`: only the
page's own origin, optionally with a per-run token), and only then the workers and the store.
"""

from __future__ import annotations

import ipaddress
import logging
import secrets
import signal
import threading
import time
from dataclasses import dataclass, field

import viser

from cop_app.app import front_panel, panels
from cop_app.app.access import AccessPolicy, BindError, check_bind, install_guards, page_url
from cop_app.app.controller import Studio
from cop_app.app.scene import SceneView

log = logging.getLogger(__name__)

LOOPBACK = ("127.0.0.1", "localhost", "::1")
REDRAW_INTERVAL_S = 0.02
"""The drawing thread gathers changes for this long before redrawing (at most 50 redraws/s)."""
AFTER_WAIT_S = 0.5
"""The figures' drawer waits at most this long for the controls' drawer to finish the same change."""


@dataclass
class App:
    """A running dashboard (see :func:`build_app`)."""

    server: viser.ViserServer = field(repr=False)
    studio: Studio = field(repr=False)
    scene: SceneView = field(repr=False)
    panels: dict[str, panels.Panel] = field(repr=False)
    port: int
    host: str
    _drawers: list[Drawer] = field(repr=False)
    token: str | None = field(default=None, repr=False)

    @property
    def url(self) -> str:
        """The page to open (with the token in its websocket address when there is one)."""
        return page_url(self.host, self.port, self.token)

    def stop(self) -> None:
        """Stop drawing, the animation, the workers and the web server."""
        for drawer in self._drawers:
            drawer.stop()
        self.scene.stop()
        self.studio.close()
        self.server.stop()


class Drawer:
    """The one thread that redraws panels: parts reported changed are gathered, then drawn once."""

    def __init__(
        self,
        name: str,
        panel_list: list[panels.Panel],
        server: viser.ViserServer,
        studio: Studio,
        notify_errors: bool = False,
        after: Drawer | None = None,
    ):
        self._panels = panel_list
        self._after = after  # a drawer whose pending redraw goes out first (the controls before the plots)
        self._idle = threading.Event()
        self._idle.set()
        self._notify_errors = notify_errors
        self._server = server
        self._studio = studio
        self._dirty: set[str] = set()
        self._cond = threading.Condition()
        self._stop = False
        self._notified_error = ""
        self.redraws = 0
        self._thread = threading.Thread(target=self._run, name=f"cop-drawer-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def invalidate(self, parts: set[str]) -> None:
        with self._cond:
            self._dirty |= parts
            if any(panel.parts & parts for panel in self._panels):
                self._idle.clear()
            self._cond.notify()

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until this drawer has drawn everything reported to it (False on timeout)."""
        return self._idle.wait(timeout_s)

    def draw_all(self) -> None:
        for panel in self._panels:
            self._draw(panel)

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(2.0)

    def _draw(self, panel: panels.Panel) -> None:
        try:
            panel.draw()
        except Exception:  # noqa: BLE001 - one broken panel must not stop the others
            log.exception("drawing the %s panel failed", panel.name)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._dirty and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
            time.sleep(REDRAW_INTERVAL_S)  # gather the burst
            if self._after is not None:
                # the controls and the scene of the same change reach the browser first: the
                # figures' messages (tens of kB of JSON each) would otherwise delay them
                self._after.wait_idle(AFTER_WAIT_S)
            with self._cond:
                dirty, self._dirty = self._dirty, set()
            for panel in self._panels:
                if panel.parts & dirty:
                    self._draw(panel)
            self.redraws += 1
            with self._cond:
                if not self._dirty:
                    self._idle.set()
            if self._notify_errors and ("error" in dirty or "status" in dirty):
                self._notify_error()

    def _notify_error(self) -> None:
        """A new error (a crashed worker, a failed job) pops up in every open tab."""
        with self._studio.state.lock:
            error = self._studio.state.error
        if not error or error == self._notified_error:
            if not error:
                self._notified_error = ""
            return
        self._notified_error = error
        for client in self._server.get_clients().values():
            try:
                client.add_notification("COP Studio: error", error, color="red", auto_close_seconds=20.0)
            except Exception:  # noqa: BLE001 - the client may just have left
                log.debug("notifying client %s of the error failed", client.client_id, exc_info=True)


def build_app(
    preset: str = "demo",
    host: str = "127.0.0.1",
    port: int = 8080,
    workers: int = 2,
    store: str | None = None,
    *,
    token: str | None = None,
    port_auto: bool = False,
) -> App:
    """Start the dashboard without blocking; returns the :class:`App` (``.server``, ``.port``, ``.url``, ``.stop()``).

    Args:
        token: a per-run token every websocket must carry (``"auto"``: a random one), or ``None``.
        port_auto: take the next free port if ``port`` is in use (else :class:`BindError`).
    """
    server, port, token = _start_server(host, port, token, port_auto)
    try:
        install_guards(server, AccessPolicy(host=host, port=port, token=token))
        studio = Studio(preset, workers=workers, store=store, front_sweep=True)  # front: sweep after a plan
    except BaseException:
        server.stop()
        raise
    scene, panel_list = _control_panels(server, studio)
    drawers, all_panels = _start_drawing(server, studio, panel_list)
    scene.start()
    app = App(
        server=server,
        studio=studio,
        scene=scene,
        panels={p.name: p for p in all_panels},
        port=server.get_port(),
        host=host,
        _drawers=drawers,
        token=token,
    )
    log.info("COP Studio at %s (preset %s, %d workers, store %s)", app.url, preset, workers, studio.store.path)
    return app


def _start_server(
    host: str, port: int, token: str | None, port_auto: bool
) -> tuple[viser.ViserServer, int, str | None]:
    """The web server on the checked address: ``(server, port, token)`` (``"auto"``: a random token).

    A bind beyond loopback is warned about; the address is checked (:func:`check_bind`) before
    viser binds it, and a port taken in between is refused, never moved silently.
    """
    if host not in LOOPBACK and not _is_loopback(host):
        log.warning(
            "binding to %s: anyone who can reach this address can run jobs on this machine%s",
            host,
            "" if token else " (add --token to require a per-run token)",
        )
    if token == "auto":
        token = secrets.token_urlsafe(24)
    port = check_bind(host, port, port_auto=port_auto)
    server = viser.ViserServer(host=host, port=port, label="COP Studio", verbose=False)
    if server.get_port() != port:  # taken between the check and the bind: refuse, never move silently
        server.stop()
        raise BindError(f"--port: {port} was taken while starting; choose another --port or add --port-auto")
    return server, port, token


def _start_drawing(
    server: viser.ViserServer, studio: Studio, panel_list: list[panels.Panel]
) -> tuple[list[Drawer], list[panels.Panel]]:
    """The two drawing threads, started: the controls and scene (``panel_list``), then the plots
    window; returns ``(drawers, every panel)``."""
    # Two drawing threads: rebuilding plotly figures (~0.1-1 s) never delays the controls or the scene.
    fast = Drawer("controls", panel_list, server, studio, notify_errors=True)
    studio.subscribe(fast.invalidate)  # changes from now on are drawn (the thread starts below)
    fast.draw_all()  # before the plots panel: a new browser gets the controls ahead of plotly.js (4.8 MB)
    plots_panel = panels.populate_plots_panel(server, studio.state, studio)
    front_plots = front_panel.populate_front_plots(server, studio, plots_panel.handles["panel"])  # front
    slow = Drawer("plots", [plots_panel, front_plots], server, studio, after=fast)
    studio.subscribe(slow.invalidate)
    slow.invalidate(set(plots_panel.parts) | set(front_plots.parts))
    for drawer in (fast, slow):
        drawer.start()
    return [fast, slow], [*panel_list, plots_panel, front_plots]


def _control_panels(server: viser.ViserServer, studio: Studio) -> tuple[SceneView, list[panels.Panel]]:
    """The theme, the 3-D scene, the docked control panel and its tabs (the scene is the first
    panel drawn)."""
    server.gui.configure_theme(
        show_share_button=False, control_width="large", brand_color=(31, 119, 180), titlebar_content=None
    )
    server.gui.main_panel.dock_left()
    server.gui.main_panel.set_width(panels.CONTROLS_WIDTH_PX)
    panels.install_page_scripts(server)
    scene = SceneView(server)
    # No image-based lighting: with viser's built-in environment map every tab convolved it (three.js
    # PMREM, then every material recompiled) about 2.5 s after opening, 2-10 s of software WebGL in
    # the browser's one GPU process, which held up every other tab's WebGL start (BENCHMARKS.md).
    server.scene.configure_environment_map(hdri=None)
    scene.docked_width_px = panels.CONTROLS_WIDTH_PX + panels.PLOTS_WIDTH_PX + 12
    state = studio.state
    # The scene is drawn first in every redraw: a control updated in the same redraw then proves
    # (websocket messages keep their order) that the scene update reached the browser before it.
    status = panels.populate_status_panel(server, state, studio)
    panel_list: list[panels.Panel] = [panels.populate_scene(scene, studio), status]
    tabs = server.gui.add_tab_group()
    with tabs.add_tab("Plan"):
        panel_list.append(panels.populate_problem_panel(server, state, studio))
        panel_list.append(panels.populate_pipeline_panel(server, state, studio))
    with tabs.add_tab("Pareto"):
        panel_list.append(panels.populate_weights_panel(server, state, studio))
        panel_list.append(panels.populate_points_panel(server, state, studio))
        panel_list.append(front_panel.populate_front_panel(server, state, studio))  # front (issue 13)
    with tabs.add_tab("View"):
        panel_list.append(
            panels.populate_animation_panel(server, state, studio, scene, play_folder=status.handles["folder"])
        )
        panel_list.append(panels.populate_layers_panel(server, state, studio, scene))
        panel_list.append(panels.populate_trajectories_panel(server, state, studio))
    with tabs.add_tab("Export"):
        panel_list.append(panels.populate_export_panel(server, state, studio))
    with tabs.add_tab("About"):
        panel_list.append(panels.populate_about_panel(server, state, studio))
    return scene, panel_list


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(
    preset: str = "demo",
    host: str = "127.0.0.1",
    port: int = 8080,
    workers: int = 2,
    store: str | None = None,
    *,
    token: bool | str | None = None,
    port_auto: bool = False,
) -> None:
    """Run the dashboard until interrupted (Ctrl-C or SIGTERM).

    Args:
        token: ``True`` (or ``"auto"``) for a random per-run token, a string for that token, or
            ``None``/``False`` for none.
    """
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    token_arg = "auto" if token is True else (token or None)
    app = build_app(preset, host=host, port=port, workers=workers, store=store, token=token_arg, port_auto=port_auto)
    print(f"COP Studio: open {app.url}  (Ctrl-C to stop)", flush=True)  # noqa: T201 - the user needs the URL

    def _terminate(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _terminate)  # stop the workers on SIGTERM too
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        log.info("COP Studio: stopping")
    finally:
        signal.signal(signal.SIGTERM, previous)
        app.stop()
