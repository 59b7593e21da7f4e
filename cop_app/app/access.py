"""Who may drive the dashboard, where it listens, and what a client may send it.

**Listening.** :func:`check_bind` binds (and closes) a socket on the requested address before
anything else starts: a port outside 0-65535, an address that is not this machine's, or a port
in use (unless ``port_auto``) is a :class:`BindError` in well under a second.

**Connections.** A browser lets any web page open a websocket to ``127.0.0.1``; without a check,
any site the user visits could drive the dashboard (start jobs, read results). Every websocket
handshake is therefore checked against an :class:`AccessPolicy` before the client is served:

* the ``Host`` header must name this server: a loopback name for a loopback bind, the bound
  address, this machine's host name, or (for a wildcard bind such as ``0.0.0.0``) any IP literal,
  and the bound port. A DNS-rebinding page (``evil.example`` resolved to ``127.0.0.1``) sends
  ``Host: evil.example:8080`` and is refused;
* the ``Origin`` header must be present and be the same ``scheme://host:port`` as the ``Host``
  header: only the page this server served may connect (a foreign page sends its own origin);
* with a token (``cop-app serve --token``, as Jupyter), the websocket URL must carry
  ``?token=<token>`` (compared in constant time). The printed URL carries it.

A refused client gets the websocket closed with code 1008 (policy violation) before any message
is sent to it, and the refusal is logged.

**Values.** Every GUI value a client sends is checked against its input's declared constraints
before viser applies it (and before any callback sees it): only the ``value`` property may be
set; a dropdown value must be one of its options; a number or slider value must be a finite
number within the input's min/max; a checkbox value a bool; a text at most
:data:`MAX_TEXT_CHARS` characters. Anything else is dropped and logged; the server's state, and
every other tab, never see it. (:class:`~cop_app.app.controller.Studio` checks the meaning of the
values again: presets only from the list, weights on the simplex, ρ in range.)

Viser 1.1 has no public hook for either check; the private attributes used are gathered in
:func:`viser_internals`, which raises if viser changes them (``tests/test_hardening_server.py``
fails then).
"""

from __future__ import annotations

import errno
import hmac
import ipaddress
import logging
import math
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from cop_app.config import InputError, PresetError

if TYPE_CHECKING:
    import viser

log = logging.getLogger(__name__)

LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
WILDCARD = frozenset({"0.0.0.0", "::", ""})
MAX_TEXT_CHARS = 10_000
POLICY_VIOLATION = 1008
"""Websocket close code for a refused client (RFC 6455: policy violation)."""


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def split_host(value: str) -> tuple[str, int | None]:
    """``"[::1]:8080"`` -> ``("::1", 8080)``; ``"localhost"`` -> ``("localhost", None)``.

    Raises:
        ValueError: a malformed host[:port].
    """
    value = value.strip().lower()
    if value.startswith("["):
        host, _, rest = value[1:].partition("]")
        if rest and not rest.startswith(":"):
            raise ValueError(f"malformed host {value!r}")
        port = rest[1:] if rest else None
    else:
        host, sep, port = value.rpartition(":")
        if not sep:
            host, port = value, None
        elif ":" in host:  # a bare IPv6 address without brackets: not a valid Host header
            raise ValueError(f"malformed host {value!r}")
    if not host:
        raise ValueError(f"malformed host {value!r}")
    if port is None:
        return host, None
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"malformed port in {value!r}")
    return host, int(port)


@dataclass(frozen=True)
class AccessPolicy:
    """The connection rules of one running dashboard.

    Args:
        host: the address the server is bound to (``127.0.0.1``, ``::1``, ``0.0.0.0``, an IP, a name).
        port: the bound port.
        token: the per-run token a websocket URL must carry, or ``None`` (no token needed).
        extra_hosts: further host names to accept in ``Host`` (e.g. a reverse proxy's name).
    """

    host: str
    port: int
    token: str | None = None
    extra_hosts: frozenset[str] = field(default_factory=frozenset)

    def allowed_host(self, name: str) -> bool:
        """Whether a ``Host`` header's host part names this server."""
        name = name.lower()
        bound = self.host.lower().strip("[]")
        if name in self.extra_hosts:
            return True
        if bound in LOOPBACK_NAMES or (_is_ip(bound) and ipaddress.ip_address(bound).is_loopback):
            return name in LOOPBACK_NAMES or (_is_ip(name) and ipaddress.ip_address(name).is_loopback)
        machine = {socket.gethostname().lower(), socket.getfqdn().lower()}
        if bound in WILDCARD:
            return _is_ip(name) or name in LOOPBACK_NAMES or name in machine
        return name == bound or name in machine

    def refusal(self, headers: Mapping[str, str], path: str) -> str | None:
        """Why a websocket handshake with these headers and request path is refused, or ``None``."""
        host_header = headers.get("Host")
        if not host_header:
            return "no Host header"
        try:
            host, port = split_host(host_header)
        except ValueError as exc:
            return str(exc)
        if not self.allowed_host(host):
            return f"Host {host_header!r} does not name this server (DNS rebinding?)"
        if (port or 80) != self.port:
            return f"Host {host_header!r} is not port {self.port}"
        origin = headers.get("Origin")
        if not origin:
            return "no Origin header (only the dashboard page may connect)"
        parts = urlsplit(origin)
        try:
            o_host, o_port = split_host(parts.netloc)
        except ValueError:
            return f"malformed Origin {origin!r}"
        default = {"http": 80, "https": 443}.get(parts.scheme)
        if default is None or o_host != host or (o_port or default) != (port or 80):
            return f"Origin {origin!r} is not this dashboard ({host_header})"
        if self.token is not None:
            given = parse_qs(urlsplit(path).query).get("token", [""])[0]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return "missing or wrong token"
        return None


def page_url(host: str, port: int, token: str | None = None) -> str:
    """The URL to open: IPv6 in brackets, a wildcard bind shown as loopback, the token in the
    websocket address the page connects to (``?websocket=ws://.../?token=...``: viser's page drops
    its own query string when it derives the websocket address)."""
    shown = "127.0.0.1" if host in WILDCARD else host
    netloc = f"[{shown}]:{port}" if ":" in shown else f"{shown}:{port}"
    if token is None:
        return f"http://{netloc}/"
    return f"http://{netloc}/?websocket=ws://{netloc}/?token={token}"


# ---------------------------------------------------------------------------------------- listening
class BindError(InputError):
    """The dashboard cannot listen on the requested address (one-line message naming --host/--port)."""


def check_bind(host: str, port: int, *, port_auto: bool = False) -> int:
    """Check that ``host:port`` can be listened on, by binding and closing a socket; returns the port.

    Args:
        host: an IP address or a name that resolves without DNS delay issues (``localhost``).
        port: 1-65535; 0 picks a free port.
        port_auto: if ``port`` is in use, return the next free port (up to 100 further) instead.

    Raises:
        BindError: port out of range, an address that does not resolve or is not on this machine,
            a port in use (without ``port_auto``) or not permitted.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise BindError(f"--port: {port!r} is outside the allowed range [1, 65535] (0: any free port)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError, ValueError) as exc:
        raise BindError(f"--host: {host!r} is not an address of this machine ({exc})") from None
    family, _, _, _, address = infos[0]
    for candidate in range(port, min(port + 101, 65536) if port_auto and port else port + 1):
        sock = socket.socket(family, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the web server does
            sock.bind((address[0], candidate, *address[2:]))
            sock.listen(1)
            return sock.getsockname()[1] if candidate == 0 else candidate
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE and port_auto:
                continue
            if exc.errno == errno.EADDRINUSE:
                raise BindError(
                    f"--port: {candidate} is in use (another server?); choose another --port or add --port-auto"
                ) from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise BindError(f"--host: {host!r} is not an address of this machine") from None
            if exc.errno == errno.EACCES:
                raise BindError(f"--port: {candidate} needs privileges; use a port above 1023") from None
            raise BindError(f"--host/--port: cannot listen on {host}:{candidate}: {exc.strerror}") from None
        finally:
            sock.close()
    raise BindError(f"--port: {port}-{min(port + 100, 65535)} are all in use")


# ---------------------------------------------------------------------------------------- values
def refuse_value(handle: Any, updates: Mapping[str, Any]) -> str | None:
    """Why a client's update of a GUI input is refused, or ``None`` (see the module docstring)."""
    import viser

    if set(updates) != {"value"}:
        return f"only 'value' may be set by a client, got {sorted(map(str, updates))}"
    value, current = updates["value"], handle.value
    if isinstance(handle, viser.GuiButtonHandle):
        return None if value is True else f"button value {value!r}"
    options = getattr(handle, "options", None)
    if options is not None:
        return None if isinstance(value, str) and value in tuple(options) else f"{value!r} is not one of the options"
    if isinstance(current, bool):
        return None if isinstance(value, bool) else f"expected true or false, got {value!r}"
    if isinstance(current, int | float):
        return _refuse_number(value, getattr(handle, "min", None), getattr(handle, "max", None))
    if isinstance(current, str):
        if not isinstance(value, str) or len(value) > MAX_TEXT_CHARS:
            return f"expected a text of at most {MAX_TEXT_CHARS} characters"
        return None
    if isinstance(current, tuple):
        if not isinstance(value, list | tuple) or len(value) != len(current):
            return f"expected {len(current)} values"
        lo, hi = getattr(handle, "min", None), getattr(handle, "max", None)
        for i, v in enumerate(value):
            why = _refuse_number(v, lo[i] if isinstance(lo, tuple) else lo, hi[i] if isinstance(hi, tuple) else hi)
            if why:
                return f"[{i}]: {why}"
        return None
    return f"inputs of type {type(current).__name__} take no client values"


def checked_number(value: Any, lo: float, hi: float, name: str) -> float:
    """``value`` as a float if it is a finite number in [lo, hi], else :class:`PresetError` naming ``name``."""
    why = _refuse_number(value, lo, hi)
    if why is not None:
        raise PresetError(f"{name}: {why}")
    return float(value)


def checked_target(target: Any) -> np.ndarray:
    """(4,) target x, y, z [m], yaw [rad] from a client: four finite numbers, else :class:`PresetError`.

    (Whether it lies in the admissible box is checked with the preset, by ``config.check_target``.)
    """
    if not isinstance(target, list | tuple | np.ndarray) or len(target) != 4:
        raise PresetError("target: expected 4 numbers x, y, z, yaw")
    for i, v in enumerate(target):
        if isinstance(v, np.floating | np.integer):
            v = v.item()
        why = _refuse_number(v, None, None)
        if why is not None:
            raise PresetError(f"target[{i}]: {why}")
    return np.asarray(target, dtype=float)


def _refuse_number(value: Any, lo: Any, hi: Any) -> str | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"expected a number, got {type(value).__name__}"
    if not math.isfinite(value):
        return f"{value!r} is not a finite number"
    # a browser's float arithmetic may land a hair outside the declared range: not a refusal
    span = abs(hi - lo) if lo is not None and hi is not None and math.isfinite(hi - lo) else 1.0
    tol = 1e-9 * max(1.0, span)
    if (lo is not None and value < lo - tol) or (hi is not None and value > hi + tol):
        return f"{value!r} is outside [{lo}, {hi}]"
    return None


# ---------------------------------------------------------------------------------------- viser hooks
@dataclass(frozen=True)
class _Internals:
    websock_server: Any
    live_connections: dict
    gui_update_handler: Any
    input_handles: dict
    update_message: type


def viser_internals(server: viser.ViserServer) -> _Internals:
    """The private parts of viser 1.1 that the two guards use, checked; the only place they are named.

    Raises:
        RuntimeError: viser changed and the guards cannot be installed (refuse to serve unguarded).
    """
    import viser
    from viser import _messages
    from viser.infra import WebsockServer

    try:
        ws = server._websock_server
        live = ws._live_connections
        handler = server.gui._handle_gui_updates
        handles = server.gui._gui_input_handle_from_uuid
        message = _messages.GuiUpdateMessage
        registered = ws._incoming_handlers.get(message, [])
    except AttributeError as exc:  # pragma: no cover - only with another viser
        raise RuntimeError(f"viser {viser.__version__} changed its internals ({exc}); cannot guard the server") from exc
    if not isinstance(ws, WebsockServer) or not isinstance(live, dict) or not isinstance(handles, dict):
        raise RuntimeError(f"viser {viser.__version__}: unexpected server internals")  # pragma: no cover
    if handler not in registered:
        raise RuntimeError(
            f"viser {viser.__version__}: the GUI update handler is not where expected"
        )  # pragma: no cover
    return _Internals(ws, live, handler, handles, message)


def install_guards(server: viser.ViserServer, policy: AccessPolicy) -> None:
    """Check every websocket handshake against ``policy`` and every GUI value a client sends."""
    internals = viser_internals(server)

    async def check_connection(conn) -> None:
        raw = internals.live_connections.get(conn.client_id)
        if raw is None:  # pragma: no cover - already gone
            return
        request = raw.request
        why = "no handshake request" if request is None else policy.refusal(request.headers, request.path)
        if why is None:
            return
        log.warning("refused a websocket client from %s: %s", raw.remote_address, why)
        await raw.close(POLICY_VIOLATION, "forbidden")

    # Registered after viser's own connect callbacks: those only create the client's handle; no
    # message is sent before every callback has run, so a refused client receives nothing.
    internals.websock_server.on_client_connect(check_connection)

    viser_update = internals.gui_update_handler

    async def checked_update(client_id, message) -> None:
        handle = internals.input_handles.get(message.uuid)
        if handle is not None:
            why = refuse_value(handle, message.updates)
            if why is not None:
                log.warning("refused a GUI value from client %s for %r: %s", client_id, handle.label, why)
                return
        await viser_update(client_id, message)

    internals.websock_server.unregister_handler(internals.update_message, viser_update)
    internals.websock_server.register_handler(internals.update_message, checked_update)
