"""Measure the dashboard's latency targets with a real headless browser: ``python scripts/measure_dashboard.py``.

Targets (COP Studio issues): page load to interactive ≤ 3 s, and server start to interactive page
≤ 5 s, with a cached preset; a second tab or a reload lists the stored points ≤ 2 s after it opens;
a cached point drawn ≤ 0.3 s after its selection; a new point on the demo preset ≤ 3 s after the
request, with the UI responsive meanwhile.

1. *Warm-up* (untimed): the preset is planned and two points are computed into the store, so the
   compiled library and the results are cached.
2. *Start*: ``serve()`` in a fresh interpreter (imports included) while the browser retries the
   URL; ready when "Connecting..." is gone and the stored points are listed.
3. *Second tab and reload*: a new tab of the running server, then a reload of it: from navigation
   start until every stored point's row is in the points table (the Pareto tab is clicked as soon
   as the controls are there, as a user would). The new tabs are opened once the jobs are idle and
   the first page has finished its own start-up (plotly.js evaluated, two frames drawn; on two
   cores a tab opened meanwhile shares them with it); ``--no-settle`` opens them at once. The
   first new tab of the run is also reported on its own.
4. *Cached point*: select a stored point in the *Trajectory* dropdown; drawn when the status line
   names it (the scene is redrawn before the status line, in one ordered websocket stream), and
   when its box plots are in the browser.
5. *New point*: Compute point, until its row is in the points table; meanwhile the time slider is
   scrubbed again and again, and the round trip (browser → server → the clock text) is timed.

Uses Debian's chromium through Playwright (never ``playwright install``): ``--chromium PATH``, else
``$COP_STUDIO_CHROMIUM``, else ``/usr/bin/chromium``. The browser tests launch it the same way
(:func:`launch_browser`, :data:`CHROMIUM_ARGS`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ENV = "COP_STUDIO_CHROMIUM"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
READY_JS = "() => !document.body.innerText.includes('Connecting...')"
NEW_POINT_WEIGHTS = ((0.1, 0.8, 0.1), (0.7, 0.1, 0.2), (0.15, 0.15, 0.7), (0.4, 0.4, 0.2), (0.3, 0.45, 0.25))
"""Off the background sweep's 0.25 grid: a point the sweep already stored is answered from the store
(it gets no new row, which the script would count as a failure)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def chromium_path(option: str | None = None) -> str:
    """The chromium to launch: ``option``, else ``$COP_STUDIO_CHROMIUM``, else ``/usr/bin/chromium``."""
    return option or os.environ.get(CHROMIUM_ENV) or DEFAULT_CHROMIUM


def launch_browser(playwright, user_data_dir: str, executable: str | None = None, extra_args=(), **options):
    """A headless persistent Chromium context with :data:`CHROMIUM_ARGS` and ``extra_args``
    (``options``: Playwright's, e.g. ``viewport``, ``accept_downloads``)."""
    return playwright.chromium.launch_persistent_context(
        user_data_dir,
        executable_path=chromium_path(executable),
        args=[*CHROMIUM_ARGS, *extra_args],
        headless=True,
        **options,
    )


def _points(studio) -> list[str]:
    with studio.state.lock:
        return list(studio.state.points)


def warm_up(preset: str, store: str, workers: int) -> dict:
    """Plan the preset and compute two points into the store (untimed preparation).

    A plan or point job that fails ends the preparation with its error (no second attempt).
    """
    from cop_app.app.controller import Studio

    t0 = time.perf_counter()
    studio = Studio(preset, workers=workers, store=store)
    try:
        with studio.state.lock:
            planned = studio.state.plan is not None
        if not planned:
            studio.request_plan()
            studio.jobs.wait_idle(3600)
        for w in ((0.6, 0.2, 0.2), (0.2, 0.2, 0.6)):
            before = _points(studio)
            if len(before) >= 2:
                break
            if not studio.request_point(w, 1e-4) or not studio.jobs.wait_idle(600):
                break  # refused (no plan) or still running after 600 s
            if _points(studio) == before:
                break  # the job failed: its error is reported below
        studio.jobs.wait_idle(600)
        with studio.state.lock:
            error = studio.state.error
        return {"seconds": time.perf_counter() - t0, "points": _points(studio), "error": error}
    finally:
        studio.close()


TABLE_TIMELINE_JS = """
(() => {
  const labels = %s;
  const poll = () => {
    const tabs = [...document.querySelectorAll('[role=tab]')];
    const pareto = tabs.find((t) => t.textContent.trim() === 'Pareto');
    if (pareto && pareto.getAttribute('aria-selected') !== 'true') {  // viser's tabs take pointer events
      for (const type of ['pointerdown', 'mousedown', 'pointerup', 'mouseup', 'click'])
        pareto.dispatchEvent(new (type.startsWith('pointer') ? PointerEvent : MouseEvent)(type, {bubbles: true, button: 0}));
    }
    const cells = new Set([...document.querySelectorAll('.cop-points td')].map((e) => e.textContent));
    if (labels.every((l) => [...cells].some((c) => c.startsWith(l)))) window.__table = performance.now();
    else requestAnimationFrame(poll);
  };
  requestAnimationFrame(poll);
})();
"""
"""From navigation start: when every stored point (``labels``) has its row in the points table."""

PAGE_TIMELINE_JS = """
(() => {
  const poll = () => {
    const text = document.body ? document.body.innerText : '';
    if (window.__connected === undefined && text.length > 50 && !text.includes('Connecting...'))
      window.__connected = performance.now();
    if (text.includes('Loaded from the store') && document.querySelector('canvas')) window.__ready = performance.now();
    else requestAnimationFrame(poll);
  };
  requestAnimationFrame(poll);
})();
"""
"""Per frame from navigation start: when the websocket is up (the GUI replaces "Connecting...") and when
the page is interactive (the stored plan and points are listed and the 3-D canvas exists)."""


def measure_start(context, preset: str, store: str, workers: int) -> dict:
    """``serve()`` in a new interpreter until the page is interactive and lists the stored points."""
    port = _free_port()
    code = f"from cop_app.app.server import serve; serve({preset!r}, port={port}, workers={workers}, store={store!r})"
    page = context.new_page()
    page.add_init_script(PAGE_TIMELINE_JS)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:
            try:
                page.goto(f"http://127.0.0.1:{port}", timeout=2000)
                break
            except Exception:  # noqa: BLE001 - not listening yet
                if proc.poll() is not None:
                    raise RuntimeError("the server exited") from None
                if time.perf_counter() - t0 > 60:
                    raise
                time.sleep(0.05)
        t_http = time.perf_counter() - t0
        page.wait_for_function("() => window.__ready !== undefined", timeout=60_000)
        t_ready = time.perf_counter() - t0
        in_page = page.evaluate("() => [window.__connected, window.__ready]")
        return {
            "http": t_http,
            "interactive": t_ready,
            "page_connected": in_page[0] / 1000.0,
            "page_ready": in_page[1] / 1000.0,
        }
    finally:
        page.close()
        proc.terminate()  # SIGTERM: our own child
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


WATCH_JS = """() => {
  window.__seen = {};
  window.__first = {};
  window.__armed = new Set();
  for (const type of ['pointerdown', 'keydown', 'input']) {
    document.addEventListener(type, () => {
      for (const key of window.__armed) window.__first[key] = performance.now();
      window.__armed.clear();
    }, true);
  }
  window.__watch = (key, predicate) => {
    window.__armed.add(key);
    const poll = () => { if (predicate()) window.__seen[key] = performance.now(); else requestAnimationFrame(poll); };
    requestAnimationFrame(poll);
  };
}"""
"""In-page timing: per watch, the first user input after it was set up (pointer, key or input event)
and the first frame at which its condition holds (``performance.now()``, ms)."""

TEXT_JS = "(text) => document.body.innerText.includes(text)"
NEW_ROW_JS = (
    "(known) => [...document.querySelectorAll('.cop-points td')].some(e => { "
    "const m = /^Point (\\d+)/.exec(e.textContent); return m && !JSON.parse(known).includes(Number(m[1])); })"
)
"""A row of a point whose id is not in ``known`` (JSON list) is in the points table."""
LEGEND_JS = (
    "(text) => [...document.querySelectorAll('.js-plotly-plot')].some(e => e.offsetParent && "
    "[...e.querySelectorAll('.legendtext')].some(t => t.textContent === text))"
)


class Watch:
    """A condition watched in the page from now on, every frame."""

    _count = 0

    def __init__(self, page, predicate_js: str, arg: str):
        Watch._count += 1
        self.page, self.key = page, f"w{Watch._count}"
        page.evaluate(f"([key, arg]) => window.__watch(key, () => ({predicate_js})(arg))", [self.key, arg])

    def seconds(self, timeout_s: float = 60.0) -> float:
        """Seconds from the first input after the watch began until its condition first held."""
        self.page.wait_for_function(
            "(key) => window.__seen[key] !== undefined && window.__first[key] !== undefined",
            arg=self.key,
            timeout=timeout_s * 1000,
        )
        return self.page.evaluate("(key) => window.__seen[key] - window.__first[key]", self.key) / 1000.0


def measure_second_tab(context, app, repeats: int) -> dict:
    """Seconds from navigation start to every stored point in the points table: new tabs, reloads."""
    with app.studio.state.lock:
        labels = [n.replace("point-", "Point ") for n in app.studio.state.points]
    script = TABLE_TIMELINE_JS % json.dumps(labels)
    tabs, reloads = [], []
    for _ in range(repeats):
        page = context.new_page()
        page.bring_to_front()  # a background tab gets no animation frames
        page.add_init_script(script)
        try:
            page.goto(app.url)
            page.wait_for_function("() => window.__table !== undefined", timeout=60_000)
            tabs.append(page.evaluate("() => window.__table") / 1000.0)
            page.reload()
            page.wait_for_function("() => window.__table !== undefined", timeout=60_000)
            reloads.append(page.evaluate("() => window.__table") / 1000.0)
        finally:
            page.close()
    return {"second_tab_s": tabs, "reload_s": reloads}


SETTLED_JS = """() => new Promise((resolve) => {
  const check = () => {
    if (window.Plotly && !window.Plotly.__copStub) requestAnimationFrame(() => requestAnimationFrame(resolve));
    else setTimeout(check, 50);
  };
  check();
})"""
"""Resolves once the page has evaluated plotly.js (its deferred loader, ``app/panels/page.py``) and
then drawn two frames: its own start-up work is done."""


def measure_in_process(context, preset: str, store: str, workers: int, repeats: int, settle: bool = True) -> dict:
    from cop_app.app.server import build_app

    app = build_app(preset, port=0, workers=workers, store=store)
    out: dict = {}
    try:
        studio = app.studio
        studio.set_auto_compute(False)
        page = context.new_page()
        page.goto(app.url)
        page.wait_for_function(READY_JS, timeout=60_000)
        page.evaluate(WATCH_JS)
        time.sleep(4.0)  # the deferred warm-up of the workers
        studio.jobs.wait_idle(120)
        app.scene.animation.playing = False  # the flying quadrotor costs software WebGL most of its frames
        t0 = time.perf_counter()
        if settle:  # a tab opened while the first one still evaluates plotly.js shares the 2 cores with it
            page.evaluate(SETTLED_JS)
        out["first_page_settle_s"] = time.perf_counter() - t0 if settle else None
        out.update(measure_second_tab(context, app, repeats))
        page.bring_to_front()
        page.get_by_role("tab", name="Tracking", exact=True).click()

        # 3. select cached points, alternately: click (pointerdown) -> status line names it / box plot shows it
        drawn, plotted = [], []
        with studio.state.lock:
            names = [n for n in studio.state.names() if n.startswith("point-")][-2:] or ["sis", "cop"]
        for i in range(2 * repeats):
            name = names[i % len(names)]
            label = name.replace("point-", "Point ") if name.startswith("point-") else name.upper()
            with studio.state.lock:
                current = studio.state.selected
            if current == name:
                continue
            page.get_by_role("combobox", name="Trajectory").click()
            option = page.get_by_role("option", name=label, exact=True)
            option.wait_for()
            seen, plot = Watch(page, TEXT_JS, f"Selected {label}:"), Watch(page, LEGEND_JS, label)
            option.click()
            drawn.append(seen.seconds())
            plotted.append(plot.seconds())
            time.sleep(0.3)
        out["select_drawn_s"], out["select_plots_s"] = drawn, plotted

        # 4. new points: Compute point (pointerdown) -> its row in the table; meanwhile rho round trips
        page.get_by_role("tab", name="Pareto", exact=True).click()
        rho_id = page.locator("label", has_text="log₁₀ ρ").first.get_attribute("for")
        rho_box = page.locator(f"[id='{rho_id}']").locator("xpath=..").locator("input.mantine-NumberInput-input")
        new_point, latencies, failures = [], [], []
        for i in range(repeats):
            studio.jobs.wait_idle(120)
            with studio.state.lock:
                known = {p.point_id for p in studio.state.points.values()}
            studio.set_weights(NEW_POINT_WEIGHTS[i % len(NEW_POINT_WEIGHTS)])  # far from the stored ones
            time.sleep(0.3)
            starts = studio.jobs.starts["point"]
            row = Watch(page, NEW_ROW_JS, json.dumps(sorted(known)))
            page.get_by_role("button", name="Compute point", exact=True).click()
            deadline = time.perf_counter() + 120.0
            k, new_id = 0, None
            while new_id is None:
                with studio.state.lock:
                    fresh = [p.point_id for p in studio.state.points.values() if p.point_id not in known]
                    error = studio.state.error
                if fresh:
                    new_id = fresh[0]
                    break
                finished = studio.jobs.starts["point"] > starts and not studio.jobs.is_busy("point")
                if finished or time.perf_counter() > deadline:  # the job failed (or never ended): no point
                    failures.append(error or "no point within 120 s")
                    break
                k += 1
                log_rho = -4.0 + 0.05 * (k % 40)
                with studio.state.lock:
                    current = studio.state.log10_rho
                if abs(current - log_rho) < 1e-9:
                    continue
                seen = Watch(page, TEXT_JS, f"ρ = {10**log_rho:.2e}")
                rho_box.fill(f"{log_rho:.2f}")
                rho_box.press("Enter")
                latencies.append(seen.seconds(timeout_s=20))
            if new_id is not None:  # from the click until its row is in the page
                new_point.append(row.seconds())
        out["new_point_s"], out["ui_roundtrip_during_job_s"] = new_point, latencies
        out["new_point_failures"] = failures
        page.close()
    finally:
        app.stop()
    return out


def _row(name: str, values, target: float | None) -> str:
    values = list(values) if isinstance(values, list | tuple) else [values]
    if not values:
        return f"{name:<48} (no sample)"
    med, worst = statistics.median(values), max(values)
    verdict = "" if target is None else ("  ok" if worst <= target else "  OVER")
    goal = "" if target is None else f"  target ≤ {target:g} s"
    return f"{name:<48} median {med:6.3f} s  max {worst:6.3f} s  (n={len(values)}){goal}{verdict}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--store", help="result store (default: a temporary file)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--chromium", help=f"the chromium executable (default: ${CHROMIUM_ENV}, else {DEFAULT_CHROMIUM})"
    )
    parser.add_argument(
        "--no-settle",
        action="store_true",
        help="open the new tabs as soon as the jobs are idle, without waiting for the first page to finish loading",
    )
    parser.add_argument("--json", help="also write every sample (seconds) to this JSON file")
    args = parser.parse_args(argv)
    chromium = chromium_path(args.chromium)
    if not Path(chromium).exists():
        print(f"error: --chromium: {chromium} is missing (apt install chromium, or pass --chromium)", file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    load_start = [round(v, 2) for v in os.getloadavg()]
    with contextlib.ExitStack() as stack:
        if args.store is None:
            args.store = os.path.join(stack.enter_context(tempfile.TemporaryDirectory()), "store.sqlite")
        prep = warm_up(args.preset, args.store, args.workers)
        print(f"warm-up (untimed): {prep['seconds']:.1f} s, {len(prep['points'])} cached points {prep['error']}")
        pw = stack.enter_context(sync_playwright())
        context = launch_browser(
            pw, stack.enter_context(tempfile.TemporaryDirectory()), chromium, viewport={"width": 1600, "height": 1000}
        )
        stack.callback(context.close)
        starts = [measure_start(context, args.preset, args.store, args.workers) for _ in range(args.repeats)]
        rest = measure_in_process(context, args.preset, args.store, args.workers, args.repeats, not args.no_settle)
    load = [round(v, 2) for v in os.getloadavg()]
    print(f"\nCOP Studio latency, preset {args.preset!r}, {args.workers} workers, {os.cpu_count()} CPUs")
    print(f"load average at the start {load_start}, at the end {load} (1, 5, 15 min)")
    print(_row("start: HTTP answers (interpreter, imports, build)", [s["http"] for s in starts], None))
    print(_row("start: page load -> websocket up", [s["page_connected"] for s in starts], None))
    print(_row("start: page load -> interactive", [s["page_ready"] for s in starts], 3.0))
    print(_row("start: process start -> interactive page", [s["interactive"] for s in starts], 5.0))
    settle = rest["first_page_settle_s"]
    print(f"new tabs opened {'at once' if settle is None else f'{settle:.2f} s after the jobs were idle'}", end="")
    print(" (--no-settle)" if settle is None else " (the first page had loaded plotly.js and drawn)")
    print(_row("second tab: page load -> points table", rest["second_tab_s"], 2.0))
    print(_row("  the first new tab of the run", rest["second_tab_s"][:1], 2.0))
    print(_row("  the later new tabs", rest["second_tab_s"][1:], 2.0))
    print(_row("reload: page load -> points table", rest["reload_s"], 2.0))
    print(_row("cached point: drawn (click -> status line)", rest["select_drawn_s"], 0.3))
    print(_row("cached point: box plots in the browser", rest["select_plots_s"], None))
    print(_row("new point: click -> row in the points table", rest["new_point_s"], 3.0))
    print(_row("UI round trip (ρ slider) while it computes", rest["ui_roundtrip_during_job_s"], None))
    if rest["new_point_failures"]:
        print(f"new points that failed: {rest['new_point_failures']}")
    if args.json:
        record = {"preset": args.preset, "load_average": {"start": load_start, "end": load}, "start": starts, **rest}
        Path(args.json).write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
