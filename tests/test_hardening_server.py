"""Hardening of the dashboard server: who may connect, what a client may send, how it starts.

* the websocket is refused for a foreign page, a DNS-rebinding page and (with ``--token``) a
  token-less URL, while the dashboard's own page works, in headless Chromium;
* the same rules through a raw websocket client (exact headers), and the policy's unit rules;
* NaN, out-of-range and foreign values from a client never reach the server's state;
* ``serve`` fails fast (exit 2, one line) on a bad host, a bad port and a port in use.
"""

from __future__ import annotations

import http.server
import math
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import pytest
import viser
import websockets.exceptions
import websockets.sync.client
from browser_helpers import chromium_context, needs_chromium, wait_for

from cop_app.app.access import AccessPolicy, page_url, refuse_value, split_host, viser_internals
from cop_app.app.server import BindError, build_app, check_bind
from cop_app.config import PresetError

PROTOCOL = f"viser-v{viser.__version__}"
CAMERA = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [3.0, 3.0, 3.0],
    "fov": 1.0,
    "near": 0.01,
    "far": 1000.0,
    "image_height": 600,
    "image_width": 800,
    "look_at": [0.0, 0.0, 0.0],
    "up_direction": [0.0, 0.0, 1.0],
}


# --------------------------------------------------------------------------------- policy rules
OWN = {"Host": "127.0.0.1:8080", "Origin": "http://127.0.0.1:8080"}


@pytest.mark.parametrize(
    ("headers", "path", "refused"),
    [
        (OWN, "/", None),
        ({"Host": "localhost:8080", "Origin": "http://localhost:8080"}, "/", None),
        ({"Host": "[::1]:8080", "Origin": "http://[::1]:8080"}, "/", None),
        ({"Host": "127.0.0.1:8080", "Origin": "http://evil.example"}, "/", "Origin"),
        ({"Host": "127.0.0.1:8080", "Origin": "http://127.0.0.1:9999"}, "/", "Origin"),
        ({"Host": "127.0.0.1:8080", "Origin": "null"}, "/", "Origin"),
        ({"Host": "127.0.0.1:8080"}, "/", "no Origin"),
        ({"Host": "evil.example:8080", "Origin": "http://evil.example:8080"}, "/", "DNS rebinding"),
        ({"Host": "127.0.0.1:9999", "Origin": "http://127.0.0.1:9999"}, "/", "port"),
        ({"Origin": "http://127.0.0.1:8080"}, "/", "no Host"),
        ({"Host": "::1:8080", "Origin": "http://[::1]:8080"}, "/", "malformed"),
    ],
)
def test_policy_accepts_only_the_dashboard_page(headers, path, refused):
    why = AccessPolicy("127.0.0.1", 8080).refusal(headers, path)
    if refused is None:
        assert why is None
    else:
        assert why is not None and refused in why


def test_policy_with_token_needs_the_token_and_the_origin():
    policy = AccessPolicy("127.0.0.1", 8080, token="s3cret-Token_x")
    assert policy.refusal(OWN, "/?token=s3cret-Token_x") is None
    assert "token" in policy.refusal(OWN, "/")
    assert "token" in policy.refusal(OWN, "/?token=s3cret")
    assert "Origin" in policy.refusal({**OWN, "Origin": "http://evil.example"}, "/?token=s3cret-Token_x")


def test_wildcard_bind_accepts_ip_literals_but_no_foreign_name():
    policy = AccessPolicy("0.0.0.0", 8080)
    lan = {"Host": "192.168.1.20:8080", "Origin": "http://192.168.1.20:8080"}
    assert policy.refusal(lan, "/") is None
    assert "DNS rebinding" in policy.refusal({"Host": "evil.example:8080", "Origin": "http://evil.example:8080"}, "/")


def test_split_host_and_page_url():
    assert split_host("[::1]:8080") == ("::1", 8080)
    assert split_host("LocalHost") == ("localhost", None)
    with pytest.raises(ValueError):
        split_host("127.0.0.1:99999")
    assert page_url("::1", 8080) == "http://[::1]:8080/"
    assert page_url("0.0.0.0", 80) == "http://127.0.0.1:80/"
    assert page_url("127.0.0.1", 8080, "abc") == "http://127.0.0.1:8080/?websocket=ws://127.0.0.1:8080/?token=abc"


def test_client_values_are_checked_against_the_input_declaration():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        slider = server.gui.add_slider("w", min=0.0, max=1.0, step=0.01, initial_value=0.5)
        dropdown = server.gui.add_dropdown("Preset", ("demo", "paper"))
        number = server.gui.add_number("x", 1.0)
        box = server.gui.add_checkbox("on", False)
        button = server.gui.add_button("go")
        assert refuse_value(slider, {"value": 0.25}) is None
        assert refuse_value(slider, {"value": 1.0 + 1e-12}) is None  # float noise at the end of the range
        for bad in (math.nan, math.inf, -0.1, 1.5, "0.5", None, True):
            assert refuse_value(slider, {"value": bad}) is not None, bad
        assert refuse_value(slider, {"min": -10.0}) is not None  # only "value" may come from a client
        assert refuse_value(dropdown, {"value": "paper"}) is None
        assert refuse_value(dropdown, {"value": "../../etc/evil.toml"}) is not None
        assert refuse_value(number, {"value": -1e6}) is None
        assert refuse_value(number, {"value": math.nan}) is not None
        assert refuse_value(box, {"value": True}) is None and refuse_value(box, {"value": 1}) is not None
        assert refuse_value(button, {"value": True}) is None and refuse_value(button, {"value": "x"}) is not None
    finally:
        server.stop()


def test_viser_internals_used_by_the_guards_are_where_expected():
    """Fails when a viser upgrade moves what :mod:`cop_app.app.access` hooks into."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        internals = viser_internals(server)
        assert isinstance(internals.websock_server, viser.infra.WebsockServer)
        assert internals.live_connections == {}
        handle = server.gui.add_slider("w", min=0.0, max=1.0, step=0.1, initial_value=0.5)
        assert any(h is handle for h in internals.input_handles.values())
    finally:
        server.stop()


# --------------------------------------------------------------------------------- bind first
def test_check_bind_refuses_bad_ports_hosts_and_a_busy_port():
    for port in (70000, -1):
        with pytest.raises(BindError, match="--port"):
            check_bind("127.0.0.1", port)
    for host in ("256.1.1.1", "10.255.255.254"):
        with pytest.raises(BindError, match="--host"):
            check_bind(host, 0)
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    try:
        with pytest.raises(BindError, match=f"{port} is in use.*--port-auto"):
            check_bind("127.0.0.1", port)
        assert check_bind("127.0.0.1", port, port_auto=True) > port
    finally:
        busy.close()
    assert check_bind("127.0.0.1", 0) > 0


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--port", "70000"], "--port: 70000"),
        (["--host", "256.1.1.1"], "--host: '256.1.1.1'"),
        (["--host", "10.255.255.254"], "--host"),
        (["--port", "BUSY"], "is in use"),
    ],
)
def test_serve_fails_fast_with_one_line_and_starts_nothing(argv, fragment, tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    argv = [str(busy.getsockname()[1]) if a == "BUSY" else a for a in argv]
    store = tmp_path / "store.sqlite"
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "cop_app.cli", "serve", "--store", str(store), *argv],
            capture_output=True,
            text=True,
            timeout=30,
        )
    finally:
        busy.close()
    elapsed = time.monotonic() - t0
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], lines
    assert elapsed < 10.0, f"took {elapsed:.1f} s"
    assert not store.exists(), "no store is created (and no worker started) before the port is bound"


# --------------------------------------------------------------------------------- raw websocket
@pytest.fixture(scope="module")
def app(tmp_path_factory):
    app = build_app("demo", port=0, workers=1, store=str(tmp_path_factory.mktemp("guard") / "store.sqlite"))
    yield app
    app.stop()


@pytest.fixture(scope="module")
def token_app(tmp_path_factory):
    app = build_app(
        "demo", port=0, workers=1, store=str(tmp_path_factory.mktemp("token") / "store.sqlite"), token="auto"
    )
    yield app
    app.stop()


def raw_client(port: int, host_header: str | None = None, origin: str | None = None, path: str = "/"):
    """A websocket to 127.0.0.1:port sending exactly these Host and Origin headers."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    uri = f"ws://{host_header or f'127.0.0.1:{port}'}{path}"
    headers = {"Origin": origin} if origin is not None else {}
    return websockets.sync.client.connect(
        uri, sock=sock, subprotocols=[PROTOCOL], additional_headers=headers, open_timeout=10, max_size=None
    )


def received(ws, seconds: float = 2.0) -> tuple[int, int | None]:
    """(messages received within ``seconds``, close code or None if still open)."""
    n, deadline = 0, time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            n += 1
        except TimeoutError:
            break
        except websockets.exceptions.ConnectionClosed as exc:
            return n, exc.rcvd.code if exc.rcvd else None
    return n, None


@pytest.mark.parametrize(
    ("host", "origin"),
    [
        (None, "http://evil.example"),
        (None, None),
        ("evil.example:{port}", "http://evil.example:{port}"),
    ],
    ids=["foreign origin", "no origin", "dns rebinding"],
)
def test_raw_websocket_from_elsewhere_gets_nothing_and_is_closed(app, host, origin):
    host = host.format(port=app.port) if host else None
    origin = origin.format(port=app.port) if origin else None
    with raw_client(app.port, host, origin) as ws:
        n, code = received(ws)
    assert (n, code) == (0, 1008)


def test_raw_websocket_from_the_own_origin_is_served(app):
    with raw_client(app.port, origin=f"http://127.0.0.1:{app.port}") as ws:
        n, code = received(ws, 1.5)
    assert code is None and n > 0


def test_token_server_refuses_a_websocket_without_the_token(token_app):
    own = f"http://127.0.0.1:{token_app.port}"
    with raw_client(token_app.port, origin=own) as ws:
        assert received(ws) == (0, 1008)
    with raw_client(token_app.port, origin=own, path="/?token=wrong") as ws:
        assert received(ws) == (0, 1008)
    with raw_client(token_app.port, origin=own, path=f"/?token={token_app.token}") as ws:
        n, code = received(ws, 1.5)
    assert code is None and n > 0


def _send_values(app, updates: list[tuple[object, dict]]) -> None:
    with raw_client(app.port, origin=f"http://127.0.0.1:{app.port}") as ws:
        ws.send(msgspec.msgpack.encode(CAMERA))  # viser counts a client as connected after its first camera
        time.sleep(0.3)
        for handle, update in updates:
            ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": update}))
        time.sleep(0.8)  # callbacks run on viser's thread pool


def test_nan_and_out_of_range_client_values_never_reach_the_state(app):
    weights = app.panels["weights"].handles["weights"]
    rho = app.panels["weights"].handles["rho"]
    preset = app.panels["problem"].handles["preset"]
    before = (app.studio.state.weights, app.studio.state.log10_rho, app.studio.state.preset_name)
    shown = [h.value for h in weights]
    evil = Path(tempfile.mkdtemp()) / "evil.toml"
    evil.write_text('name = "evil"\n[trajectory]\npieces = 2\n')
    _send_values(
        app,
        [
            (weights[0], {"value": math.nan}),
            (weights[1], {"value": 7.0}),
            (rho, {"value": math.inf}),
            (preset, {"value": str(evil)}),
            (preset, {"value": "../presets/paper"}),
            (weights[2], {"max": 100.0}),
        ],
    )
    after = (app.studio.state.weights, app.studio.state.log10_rho, app.studio.state.preset_name)
    assert after == before
    assert all(math.isfinite(w) for w in app.studio.state.weights)
    assert [h.value for h in weights] == shown and weights[2].max == 1.0
    # a valid value from the same client still works (the guard is not a blanket refusal)
    _send_values(app, [(weights[0], {"value": 0.6})])
    wait_for(lambda: abs(app.studio.state.weights[0] - 0.6) < 1e-9, 10, "the valid weight")
    assert abs(sum(app.studio.state.weights) - 1.0) < 1e-9


def test_controller_entry_points_refuse_bad_values(app):
    studio = app.studio
    before = studio.state.weights
    assert studio.set_weight(0, math.nan) == before
    assert studio.set_weight(5, 0.5) == before
    assert studio.set_weight(1, 2.0) == before
    assert math.isfinite(studio.set_log10_rho(math.nan))
    assert "not allowed" in studio.load_problem("/etc/passwd.toml")
    assert "not allowed" in studio.load_problem(str(Path(__file__).parent.parent / "presets" / "paper.toml"))
    assert "target[0]" in studio.set_target([math.nan, 0, 0, 0])
    assert "4 numbers" in studio.set_target([1, 2])
    assert studio.request_export("cop", "../../x", lambda *a: None) is False
    studio.set_shown("no-such-trajectory", True)
    assert "no-such-trajectory" not in studio.state.shown
    assert studio.state.preset_name == "demo"
    with pytest.raises(PresetError):
        studio._preset_source(None)


# --------------------------------------------------------------------------------- real browser

PROBE = """
async ([url, protocol]) => {
  // until the first message arrives, the server closes the socket, or 20 s pass
  const r = {open: false, messages: 0, close: null};
  await new Promise((resolve) => {
    const ws = new WebSocket(url, [protocol]);
    ws.onopen = () => { r.open = true; };
    ws.onmessage = () => { r.messages += 1; ws.close(); resolve(); };
    ws.onclose = (e) => { if (r.messages === 0) { r.close = e.code; } resolve(); };
    setTimeout(() => { ws.close(); resolve(); }, 20000);
  });
  return r;
}
"""


class _Foreign(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 - http.server's name
        body = b"<html><body>somebody else's page</body></html>"
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def foreign_site():
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Foreign)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/"
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture(scope="module")
def chromium():
    # evil.example resolves to this machine: what a DNS-rebinding attacker arranges
    with chromium_context(extra_args=["--host-resolver-rules=MAP evil.example 127.0.0.1"]) as context:
        yield context


def _connected(page, timeout_s: float) -> bool:
    try:
        page.wait_for_function(
            "() => document.body && document.body.innerText.includes('COP Studio') "
            "&& !document.body.innerText.includes('Connecting...')",
            timeout=timeout_s * 1000,
        )
        return True
    except Exception:  # noqa: BLE001 - playwright's TimeoutError
        return False


@needs_chromium
@pytest.mark.browser
@pytest.mark.slow  # about 30-50 s on 2 busy cores; the raw-websocket tests above cover the same rules by default
def test_browser_own_page_works_foreign_page_and_rebinding_are_refused(chromium, app, foreign_site):
    own = chromium.new_page()
    own.goto(app.url)
    assert _connected(own, 60), "the dashboard's own page must connect"
    mine = own.evaluate(PROBE, [f"ws://127.0.0.1:{app.port}", PROTOCOL])
    assert mine["open"] and mine["messages"] > 0 and mine["close"] in (None, 1005, 1000)

    foreign = chromium.new_page()
    foreign.goto(foreign_site)
    theirs = foreign.evaluate(PROBE, [f"ws://127.0.0.1:{app.port}", PROTOCOL])
    assert theirs["messages"] == 0 and theirs["close"] == 1008, theirs

    rebound = chromium.new_page()
    rebound.goto(f"http://evil.example:{app.port}/")  # the static page loads, the websocket must not
    assert not _connected(rebound, 4)
    probe = rebound.evaluate(PROBE, [f"ws://evil.example:{app.port}", PROTOCOL])
    assert probe["messages"] == 0 and probe["close"] == 1008, probe
    assert _connected(own, 5), "the own page stays connected throughout"
    for p in (own, foreign, rebound):
        p.close()


@needs_chromium
@pytest.mark.browser
@pytest.mark.slow  # about 30-50 s on 2 busy cores; the raw-websocket tests above cover the same rules by default
def test_browser_token_url_works_and_the_plain_url_is_refused(chromium, token_app):
    plain = chromium.new_page()
    plain.goto(f"http://127.0.0.1:{token_app.port}/")
    assert not _connected(plain, 5), "without the token the page must not connect"
    with_token = chromium.new_page()
    with_token.goto(token_app.url)
    assert _connected(with_token, 60), "the printed URL (with the token) must connect"
    plain.close()
    with_token.close()


def test_serve_token_flag_prints_a_url_whose_token_is_required(tmp_path):
    import re
    import signal

    proc = subprocess.Popen(
        [sys.executable, "-m", "cop_app.cli", "serve", "--port", "0", "--token", "--workers", "1"]
        + ["--store", str(tmp_path / "s.sqlite")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 60
        while "COP Studio: open" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, proc.stderr.read()
        match = re.search(r"http://127\.0\.0\.1:(\d+)/\?websocket=ws://127\.0\.0\.1:\1/\?token=([\w-]{20,})", line)
        assert match, line
        port, token = int(match.group(1)), match.group(2)
        own = f"http://127.0.0.1:{port}"
        with raw_client(port, origin=own) as ws:
            assert received(ws) == (0, 1008)
        with raw_client(port, origin=own, path=f"/?token={token}") as ws:
            n, code = received(ws, 2.0)
        assert code is None and n > 0
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
