"""Scripts that run in the browser: the tab title, the space-bar shortcut, figure downloads and
the deferred loading of plotly.js (a new tab shows its controls before the figures)."""

from __future__ import annotations

import json
from pathlib import Path

import viser
from viser import _messages


def run_javascript(target, source: str) -> None:
    """Run ``source`` in the browser: ``target`` is ``server.gui`` (every tab, also later ones) or a
    ``viser.ClientHandle`` (that tab only). Viser 1.1 has no public call for it; its own plotly
    set-up uses this message."""
    message = _messages.RunJavascriptMessage(source=source)
    if isinstance(target, viser.ClientHandle):
        target._websock_connection.queue_message(message)
    else:
        target._websock_interface.queue_message(message)


PAGE_SCRIPT = """
(() => {
  document.title = "COP Studio";
  if (window.__copStudio) return;
  window.__copStudio = true;
  new MutationObserver(() => { if (document.title !== "COP Studio") document.title = "COP Studio"; })
    .observe(document.querySelector("title") || document.head, {childList: true, subtree: true, characterData: true});
  document.addEventListener("keydown", (e) => {
    if (e.code !== "Space" || e.repeat || e.ctrlKey || e.metaKey || e.altKey) return;
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.tagName === "SELECT" || t.isContentEditable)) return;
    const button = [...document.querySelectorAll("button")].find((b) => /^(Play|Pause)( \\(space\\))?$/.test(b.textContent.trim()));
    if (button) { e.preventDefault(); button.click(); }
  }, true);
})();
"""
"""Runs in every tab: the browser tab's title, and the space bar clicking Play/Pause (not while typing)."""


def figure_download_script(tag: str, fmt: str, filename: str) -> str:
    """JavaScript saving the visible plotly figure whose ``layout.meta`` is ``tag`` as PNG or SVG
    (after loading plotly.js if the tab has not yet, :data:`PLOTLY_LOADER`)."""
    args = json.dumps({"format": fmt, "filename": filename, "scale": 2 if fmt == "png" else 1})
    return (
        "(() => { const go = () => { const d = [...document.querySelectorAll('.js-plotly-plot')].find("
        f"(e) => e.layout && e.layout.meta === {json.dumps(tag)}); "
        f"if (d && window.Plotly) window.Plotly.downloadImage(d, {args}); }}; "
        "if (window.__copAfterPlotly) window.__copAfterPlotly(go); else go(); })();"
    )


PLOTLY_LOADER = """
(() => {
  if (window.Plotly && !window.Plotly.__copStub) return;
  const calls = new Map();
  const record = (el, data, layout, config) => { calls.set(el, [data, layout, config]); return Promise.resolve(el); };
  window.Plotly = {__copStub: true, react: record, newPlot: record, purge: (el) => { calls.delete(el); }};
  const source = %s;
  const after = [];
  let loaded = false;
  const load = () => {
    if (loaded) return;
    loaded = true;
    new Function(source)();
    const drawn = [];
    for (const [el, args] of calls) if (el.isConnected) drawn.push(window.Plotly.react(el, ...args));
    calls.clear();
    Promise.all(drawn).finally(() => { for (const fn of after.splice(0)) fn(); });
  };
  // run fn once plotly.js is there and the figures are drawn (loading it now if it is not)
  window.__copAfterPlotly = (fn) => { if (loaded && !after.length) fn(); else { after.push(fn); load(); } };
  // never in the middle of a drag or typing: evaluating plotly.js holds the page's thread for 0.5-3 s
  let lastInput = -1e9, held = false;
  for (const type of ["pointerdown", "keydown", "wheel", "input"])
    window.addEventListener(type, () => { lastInput = performance.now(); held = held || type === "pointerdown"; }, true);
  window.addEventListener("pointerup", () => { lastInput = performance.now(); held = false; }, true);
  const t0 = performance.now();
  const whenQuiet = () => {
    const busy = held || performance.now() - lastInput < %d;
    if (busy && performance.now() - t0 < %d) setTimeout(whenQuiet, 100);
    else (window.requestIdleCallback || setTimeout)(load, {timeout: %d});
  };
  const wait = () => {
    if (document.querySelector(".cop-points-panel") || performance.now() - t0 > %d) setTimeout(whenQuiet, %d);
    else setTimeout(wait, 30);
  };
  wait();
})();
"""
"""Loads plotly.js in a tab only after its controls are painted. Until then a stand-in
``window.Plotly`` records each figure's latest ``Plotly.react`` call, and replays them when the
real library is there. Viser 1.1 would evaluate plotly.js (4.8 MB, 0.5-3 s of the page's only
thread on two busy cores) and lay out the figures in the same batch as the first controls,
which kept a new tab's points table hidden behind them."""
PLOTLY_WAIT_MS = 3000
"""plotly.js is loaded once the points table is in the page, or at the latest this long after
plotly.js arrived (the Pareto tab was not opened)..."""
PLOTLY_AFTER_TABLE_MS = 700
"""...not before this long after that (a click or a reload right after the table appears is not
held up)..."""
PLOTLY_QUIET_MS = 1000
"""...nor within this long of the user's last click, key or wheel, nor while a button is held (a
drag split by a long pause would reach the server as two bursts), unless the user has been busy
for PLOTLY_FORCE_MS since plotly.js arrived; then when the page is idle (at most PLOTLY_IDLE_MS)."""
PLOTLY_FORCE_MS = 15000
PLOTLY_IDLE_MS = 1500


def install_deferred_plotly(server: viser.ViserServer) -> None:
    """Send plotly.js to every tab through :data:`PLOTLY_LOADER` instead of viser's own eager
    message. Call before the first ``add_plotly``; a second call does nothing."""
    gui = server.gui
    if getattr(gui, "_setup_plotly_js", True):  # viser 1.1's flag: plotly.js already queued
        return
    import plotly

    source = (Path(plotly.__file__).parent / "package_data" / "plotly.min.js").read_text(encoding="utf-8")
    gui._websock_interface.queue_message(
        _messages.RunJavascriptMessage(
            source=PLOTLY_LOADER
            % (
                json.dumps(source),
                PLOTLY_QUIET_MS,
                PLOTLY_FORCE_MS,
                PLOTLY_IDLE_MS,
                PLOTLY_WAIT_MS,
                PLOTLY_AFTER_TABLE_MS,
            )
        )
    )
    gui._setup_plotly_js = True  # viser then sends no second copy


def install_page_scripts(server: viser.ViserServer) -> None:
    """The tab title and the keyboard shortcut (see :data:`PAGE_SCRIPT`), in every tab once it is
    connected (a script queued before a tab connects was not run by viser 1.1.1's client)."""
    server.on_client_connect(lambda client: run_javascript(client, PAGE_SCRIPT))
