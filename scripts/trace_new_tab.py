"""What a new dashboard tab waits on: ``python scripts/trace_new_tab.py [--tabs 2] [--settle-main]``.

A diagnostic beside :mod:`measure_dashboard` (same browser, same order: a first page, the jobs
idle, then new tabs and reloads). Prints per new tab and reload, from its navigation start:

* when its points table was complete, its first paint and its long tasks (Long Tasks API);
* when the server accepted its websocket and sent the replay (viser's message producer wrapped);
* the first page's long tasks in that window, and every shader the first page compiled (WebGL
  hooks: ``SHADER_NAME`` and ``USE_ENVMAP``), with times from the first page's navigation.

``--settle-main`` waits for the first page to draw two frames before the first new tab.
Numbers in BENCHMARKS.md's dashboard-latency section come from this script and ``measure_dashboard``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import measure_dashboard as md  # noqa: E402 - the sibling script

EVENTS: list[tuple[float, str, dict]] = []

LONGTASKS_JS = """
window.__lt = [];
new PerformanceObserver((l) => { for (const e of l.getEntries()) window.__lt.push([e.startTime, e.duration]); })
  .observe({type: 'longtask', buffered: true});
"""
SHADERS_JS = """
window.__shaders = [];
for (const P of [WebGLRenderingContext.prototype, WebGL2RenderingContext.prototype]) {
  const original = P.shaderSource;
  P.shaderSource = function (shader, src) {
    const name = (src.match(/#define SHADER_NAME ([^\\n]*)/) || ['', ''])[1].trim();
    window.__shaders.push([performance.now(), name + (src.includes('#define USE_ENVMAP') ? ' USE_ENVMAP' : '')]);
    return original.call(this, shader, src);
  };
}
"""


def _instrument_server() -> None:
    """Timestamp, in the server, when each websocket's producers start and each window is sent."""
    import viser.infra._infra as infra

    original = infra._message_producer

    async def producer(websocket, buffer, client_id, backlog_done_message=None):
        if buffer.persistent_messages:  # the broadcast buffer: the replay, then live messages
            EVENTS.append((time.time(), "accepted", {"client": client_id, "buffered": len(buffer.message_from_id)}))
            send = websocket.send

            async def timed_send(data):
                await send(data)
                EVENTS.append((time.time(), "sent", {"client": client_id, "bytes": len(data)}))

            websocket.send = timed_send
        return await original(websocket, buffer, client_id, backlog_done_message)

    infra._message_producer = producer


def _report(tab: dict, main: dict) -> None:
    origin = tab["origin"] / 1000.0
    end = origin + tab["table"] / 1000.0
    print(f"\n{tab['what']}: points table at {tab['table'] / 1000:.2f} s, first paint {tab['paint']:.0f} ms")
    print("  its long tasks (start, duration ms):", [(round(a), round(d)) for a, d in tab["lt"] if a < tab["table"]])
    sent = [e for e in EVENTS if origin <= e[0] <= end and e[1] == "sent"]
    for t, kind, data in EVENTS:
        if origin <= t <= end and kind == "accepted":
            print(
                f"  server: websocket accepted at {1000 * (t - origin):.0f} ms ({data['buffered']} buffered messages)"
            )
    if sent:
        print(f"  server: {len(sent)} windows sent, the last at {1000 * (sent[-1][0] - origin):.0f} ms")
    shift = main["origin"] - tab["origin"]
    busy = [(round(a + shift), round(d)) for a, d in main["lt"] if a + shift < tab["table"] and a + shift + d > 0]
    print("  the first page's long tasks overlapping this window (start ms from this navigation, duration):", busy)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--store", help="result store (default: a temporary file)")
    parser.add_argument("--tabs", type=int, default=2)
    parser.add_argument("--settle-main", action="store_true", help="let the first page draw before the new tabs")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from cop_app.app.server import build_app

    _instrument_server()
    with contextlib.ExitStack() as stack:
        if args.store is None:
            args.store = str(Path(stack.enter_context(tempfile.TemporaryDirectory())) / "store.sqlite")
        md.warm_up(args.preset, args.store, 2)
        pw = stack.enter_context(sync_playwright())
        context = md.launch_browser(
            pw, stack.enter_context(tempfile.TemporaryDirectory()), viewport={"width": 1600, "height": 1000}
        )
        stack.callback(context.close)
        app = build_app(args.preset, port=0, workers=2, store=args.store)
        stack.callback(app.stop)
        app.studio.set_auto_compute(False)
        first = context.new_page()
        first.add_init_script(LONGTASKS_JS)
        first.add_init_script(SHADERS_JS)
        first.goto(app.url)
        first.wait_for_function(md.READY_JS, timeout=60_000)
        time.sleep(4.0)  # as measure_dashboard: the workers' deferred warm-up, then the sweep
        app.studio.jobs.wait_idle(120)
        app.scene.animation.playing = False
        if args.settle_main:
            t0 = time.perf_counter()
            first.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")
            print(f"the first page drew two frames after {time.perf_counter() - t0:.2f} s")
        with app.studio.state.lock:
            labels = [n.replace("point-", "Point ") for n in app.studio.state.points]
        tabs = []
        for i in range(args.tabs):
            page = context.new_page()
            page.bring_to_front()
            page.add_init_script(md.TABLE_TIMELINE_JS % json.dumps(labels))
            page.add_init_script(LONGTASKS_JS)
            for what in (f"new tab {i + 1}", f"reload of new tab {i + 1}"):
                if what.startswith("new"):
                    page.goto(app.url)
                else:
                    page.reload()
                page.wait_for_function("() => window.__table !== undefined", timeout=60_000)
                tab = page.evaluate(
                    "() => ({origin: performance.timeOrigin, table: window.__table, lt: window.__lt, paint: "
                    "(performance.getEntriesByName('first-paint')[0] || {startTime: NaN}).startTime})"
                )
                tabs.append({**tab, "what": what})
            page.close()
        main_info = first.evaluate(
            "() => ({origin: performance.timeOrigin, lt: window.__lt, shaders: window.__shaders})"
        )
    for tab in tabs:
        _report(tab, main_info)
    print("\nshaders compiled by the first page (s from its navigation):")
    print("  " + ", ".join(f"{t / 1000:.2f} {name or '(material)'}" for t, name in main_info["shaders"][::2]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
