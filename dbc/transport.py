"""A python-can bus from a spec string: ``make_bus("virtual:ch")``, ``make_bus("socketcan:vcan0")``,
``make_bus("remote:ws://127.0.0.1:54701")`` (entry points and tests only: a node is handed its bus).

The in-process channel is :mod:`cangrip.dbc.virtual`, the loopback server :mod:`cangrip.dbc.remote`, the
asyncio transport :mod:`cangrip.dbc.asyncbus`.
"""

from __future__ import annotations

import contextlib
import functools
import ipaddress
import re
from typing import Any
from urllib.parse import urlsplit

import can

from cangrip.dbc.virtual import FilteringVirtualBus

__all__ = [
    "make_bus",
    "parse_bus_spec",
]

_IFACE_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,15}$")
_VIRTUAL_CHANNEL_RE = re.compile(r"^\S{1,200}$")
_DEFAULT_VIRTUAL_CHANNEL = "cangrip"




def parse_bus_spec(spec: str) -> dict[str, Any]:
    """Turn a bus spec (``virtual[:ch]``, ``socketcan:vcan0``, ``remote:ws://127.0.0.1:<port>``) into kwargs.

    :raises ValueError: one line naming the spec and what is wrong with it.
    """
    if not isinstance(spec, str):
        raise ValueError(f"bus spec {spec!r}: must be a string like 'virtual:ch', 'socketcan:vcan0'")
    kind, sep, rest = spec.strip().partition(":")
    if kind == "virtual":
        channel = rest if sep else _DEFAULT_VIRTUAL_CHANNEL
        if not _VIRTUAL_CHANNEL_RE.match(channel):
            raise ValueError(f"bus spec {spec!r}: virtual channel must be 1-200 non-blank characters")
        return {"interface": "virtual", "channel": channel, "receive_own_messages": False}
    if kind == "socketcan":
        if not sep or not _IFACE_RE.match(rest):
            raise ValueError(f"bus spec {spec!r}: socketcan needs an interface name like 'socketcan:vcan0'")
        return {"interface": "socketcan", "channel": rest}
    if kind == "remote":
        return {"interface": "remote", "channel": _check_remote_url(spec, rest)}
    raise ValueError(f"bus spec {spec!r}: unknown kind {kind!r} (expected virtual, socketcan or remote)")


def _check_remote_url(spec: str, url: str) -> str:
    parts = urlsplit(url)
    if parts.scheme != "ws":
        raise ValueError(f"bus spec {spec!r}: remote needs a ws:// URL like 'remote:ws://127.0.0.1:54701'")
    try:
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"bus spec {spec!r}: bad port ({exc})") from exc
    if port is None or not 0 < port < 65536:
        raise ValueError(f"bus spec {spec!r}: remote URL needs a port 1-65535")
    host = parts.hostname or ""
    if host != "localhost":
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            raise ValueError(f"bus spec {spec!r}: remote host {host!r} is not loopback (only 127.0.0.0/8)")
    return url


def make_bus(spec: str, **kw: Any) -> can.BusABC:
    """Open a python-can bus from a spec string; extra keyword arguments go to ``can.Bus``.

    For entry points and test fixtures only (a node is handed its bus). ``virtual`` buses are opened with
    ``receive_own_messages=False`` unless ``kw`` says otherwise, as a :class:`FilteringVirtualBus`
    (python-can's VirtualBus applying each receiver's ``can_filters`` before it copies a frame to it).

    :raises ValueError: bad spec (one line naming it).
    :raises can.CanError: the interface could not be opened (e.g. no vcan0, no remote server).
    """
    config = parse_bus_spec(spec)
    config.update(kw)
    try:
        if config["interface"] == "remote":
            config.pop("interface")
            return _safe_remote_bus_class()(**config)
        if config["interface"] == "virtual":
            config.pop("interface")
            return FilteringVirtualBus(**config)
        return can.Bus(**config)
    except (OSError, AssertionError) as exc:  # python-can-remote asserts on a bad handshake
        raise can.CanInitializationError(f"bus spec {spec!r}: cannot open: {exc}") from exc


@functools.cache
def _safe_remote_bus_class() -> type[can.BusABC]:
    """python-can-remote's RemoteBus, with a shutdown that survives a server that is already gone."""
    from can_remote.client import RemoteBus
    from can_remote.websocket import WebsocketClosed

    class SafeRemoteBus(RemoteBus):
        """RemoteBus whose shutdown() does not raise OSError when the server closed the connection first."""

        def shutdown(self) -> None:
            if self._is_shutdown:
                return
            try:
                super().shutdown()
            except (OSError, WebsocketClosed, can.CanError):
                with contextlib.suppress(OSError):
                    self.socket.close()
                can.BusABC.shutdown(self)

    return SafeRemoteBus
