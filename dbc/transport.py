"""A python-can bus from a spec string: ``make_bus("virtual:ch")``, ``make_bus("socketcan:vcan0")``,
``make_bus("remote:ws://127.0.0.1:54701")``, ``make_bus("pcan:PCAN_USBBUS1,bitrate=500000")``, or
``make_bus(None)``: python-can's own configuration (entry points and tests only: a node is handed its bus).

The grammar (docs/buses.md): ``INTERFACE[:CHANNEL][,KEY=VALUE...]``.

* ``virtual[:CH]`` — the project's in-process channel (:class:`cangrip.dbc.virtual.ChannelBus`; CH
  defaults to ``cangrip``), not python-can's ``VirtualBus``.
* ``remote:ws://127.0.0.1:PORT[/]`` — a python-can-remote server on loopback (only 127.0.0.0/8 or
  localhost).
* any other interface python-can knows (``can.interfaces.VALID_INTERFACES``: ``socketcan``, ``pcan``,
  ``kvaser``, ``vector``, ``slcan``, ``serial``, ``gs_usb``, ...) — handed to ``can.Bus(interface=...,
  channel=CHANNEL, KEY=VALUE...)``; CHANNEL and every VALUE are converted as python-can converts its
  configuration files' values (``can.util.cast_from_string``: ``500000`` is an int, ``0.5`` a float,
  ``true`` a bool, anything else a string). python-can adds what the spec does not name from its own
  configuration, as ``can.Bus`` always does.
* ``None`` (no ``--bus``) — python-can's configuration (``can.util.load_config``: ``can.rc``, the
  ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` environment, ``~/.canrc`` and the
  other config files) when it names an interface; else the project's default ``virtual:cangrip``.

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
import can.util
from can.interfaces import VALID_INTERFACES

from cangrip.dbc.virtual import ChannelBus

__all__ = [
    "DEFAULT_SPEC",
    "configured_spec",
    "format_bus_spec",
    "make_bus",
    "parse_bus_spec",
]

_IFACE_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,15}$")
_VIRTUAL_CHANNEL_RE = re.compile(r"^[^\s,]{1,200}$")
_KIND_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_DEFAULT_VIRTUAL_CHANNEL = "cangrip"
#: the bus when neither ``--bus`` nor python-can's configuration names one
DEFAULT_SPEC = f"virtual:{_DEFAULT_VIRTUAL_CHANNEL}"
#: the project's own kinds (not handed to can.Bus as they are)
_PROJECT_KINDS = ("virtual", "remote")
#: python-can interfaces a spec may not name, and why
_REFUSED = {"udp_multicast": "multicast leaves this host (the project keeps to loopback: use remote:ws://127.0.0.1:PORT)"}
#: keys that name the bus itself, given by the spec's prefix
_RESERVED_KEYS = frozenset({"interface", "bustype", "channel", "ignore_config", "config_context"})


def known_interfaces() -> str:
    """The interfaces a spec may name, for an error message: the project's and python-can's."""
    pc = sorted(set(VALID_INTERFACES) - set(_REFUSED) - {"virtual", "remote", "cangrip"})
    return f"virtual, remote (the project's), and python-can's: {', '.join(pc)}"


def parse_bus_spec(spec: str | None) -> dict[str, Any]:
    """Turn a bus spec (module docstring) into keyword arguments: ``interface``, ``channel`` and the rest.

    ``None`` gives python-can's configuration, or the project's default (``virtual:cangrip``) when that
    names no interface.

    :raises ValueError: one line naming the spec (or python-can's configuration) and what is wrong with it.
    """
    if spec is None:
        return _from_python_can_config()
    if not isinstance(spec, str):
        raise ValueError(f"bus spec {spec!r}: must be a string like 'virtual:ch', 'socketcan:vcan0'")
    head, _, tail = spec.strip().partition(",")
    kind, sep, rest = head.partition(":")
    if kind == "cangrip":  # the channel's python-can interface name (its entry point): the same bus
        kind = "virtual"
    if kind == "remote":  # the URL is the channel; no options
        if tail:
            raise ValueError(f"bus spec {spec!r}: remote takes no ,KEY=VALUE options")
        return {"interface": "remote", "channel": _check_remote_url(spec, rest)}
    options = _parse_options(spec, tail) if tail else {}
    if kind == "virtual":
        channel = rest if sep else _DEFAULT_VIRTUAL_CHANNEL
        if not _VIRTUAL_CHANNEL_RE.match(channel):
            raise ValueError(f"bus spec {spec!r}: virtual channel must be 1-200 characters, no blank or comma")
        return {"interface": "virtual", "channel": channel, "receive_own_messages": False, **options}
    if not _KIND_RE.match(kind):
        raise ValueError(f"bus spec {spec!r}: expected INTERFACE[:CHANNEL][,KEY=VALUE...], e.g. 'virtual:ch', "
                         "'socketcan:vcan0', 'pcan:PCAN_USBBUS1,bitrate=500000'")
    if kind in _REFUSED:
        raise ValueError(f"bus spec {spec!r}: {kind} is not offered: {_REFUSED[kind]}")
    if kind not in VALID_INTERFACES:
        raise ValueError(f"bus spec {spec!r}: unknown kind {kind!r} (no python-can interface of that name); "
                         f"known: {known_interfaces()}")
    if kind == "socketcan":
        if not sep or not _IFACE_RE.match(rest):
            raise ValueError(f"bus spec {spec!r}: socketcan needs an interface name like 'socketcan:vcan0'")
        return {"interface": "socketcan", "channel": rest, **options}
    config: dict[str, Any] = {"interface": kind}
    if sep:
        if not rest.strip():
            raise ValueError(f"bus spec {spec!r}: empty channel after '{kind}:' (leave out the ':' for none)")
        config["channel"] = can.util.cast_from_string(rest.strip())
    return config | options


def _parse_options(spec: str, tail: str) -> dict[str, Any]:
    options: dict[str, Any] = {}
    for item in tail.split(","):
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not _KEY_RE.match(key) or not value:
            raise ValueError(f"bus spec {spec!r}: option {item.strip()!r} is not KEY=VALUE")
        if key in _RESERVED_KEYS:
            raise ValueError(f"bus spec {spec!r}: option {key!r} is given by the spec's INTERFACE:CHANNEL prefix")
        if key in options:
            raise ValueError(f"bus spec {spec!r}: option {key!r} given twice")
        options[key] = can.util.cast_from_string(value)
    return options


def _python_can_names_an_interface() -> bool:
    """Whether any of python-can's configuration sources (can.rc, environment, config files) sets one."""
    sources = (dict(can.rc), can.util.load_environment_config(), can.util.load_file_config())
    return any(src.get("interface") or src.get("bustype") for src in sources)


def _from_python_can_config() -> dict[str, Any]:
    if not _python_can_names_an_interface():
        return parse_bus_spec(DEFAULT_SPEC)
    try:
        config = dict(can.util.load_config())
    except can.CanInterfaceNotImplementedError as exc:
        raise ValueError(f"python-can configuration (can.rc, CAN_INTERFACE, ~/.canrc): {exc}; "
                         f"known: {known_interfaces()}") from None
    except ValueError as exc:  # e.g. a timing the config file gets wrong
        raise ValueError(f"python-can configuration (can.rc, CAN_INTERFACE, ~/.canrc): {exc}") from None
    kind = config.get("interface")
    if kind == "cangrip":
        kind = config["interface"] = "virtual"
    if kind == "remote":
        config["channel"] = _check_remote_url("python-can configuration", str(config.get("channel") or ""))
    if kind in _REFUSED:
        raise ValueError(f"python-can configuration: interface {kind} is not offered: {_REFUSED[kind]}")
    if kind == "virtual":  # the project's channel, as the spec 'virtual:CH'
        channel = config.get("channel")
        config["channel"] = _DEFAULT_VIRTUAL_CHANNEL if channel is None else str(channel)
        config.setdefault("receive_own_messages", False)
    elif config.get("channel") is None:
        config.pop("channel", None)
    return config


def configured_spec() -> str | None:
    """python-can's configured bus as a spec string (for a child process's ``--bus``), None if it names none.

    :raises ValueError: the configuration names an interface python-can does not know.
    """
    if not _python_can_names_an_interface():
        return None
    return format_bus_spec(_from_python_can_config())


def format_bus_spec(config: dict[str, Any]) -> str:
    """The spec string of keyword arguments from :func:`parse_bus_spec` (``parse_bus_spec`` gives them back
    for channels and values without a comma)."""
    config = dict(config)
    kind = config.pop("interface")
    channel = config.pop("channel", None)
    if kind == "virtual" and config.get("receive_own_messages") is False:
        config.pop("receive_own_messages")
    head = kind if channel is None else f"{kind}:{channel}"
    return ",".join([head, *(f"{k}={v}" for k, v in config.items() if v is not None)])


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


def make_bus(spec: str | None = None, **kw: Any) -> can.BusABC:
    """Open a python-can bus from a spec string (module docstring); extra keyword arguments go to the bus.

    For entry points and test fixtures only (a node is handed its bus). ``virtual`` buses are the project's
    :class:`~cangrip.dbc.virtual.ChannelBus` (sender-side acceptance filters, a recorder, a wake-up hook),
    opened with ``receive_own_messages=False`` unless ``kw`` says otherwise. ``None``: python-can's
    configuration, else ``virtual:cangrip``.

    :raises ValueError: bad spec, or arguments the interface does not take (one line naming the spec).
    :raises can.CanError: the interface could not be opened (e.g. no vcan0, no remote server, no driver).
    """
    config = parse_bus_spec(spec)
    config.update(kw)
    shown = "python-can's configuration" if spec is None else f"bus spec {spec!r}"
    try:
        if config["interface"] == "remote":
            config.pop("interface")
            return _safe_remote_bus_class()(**config)
        if config["interface"] == "virtual":
            config.pop("interface")
            return ChannelBus(**config)
        if spec is None:  # load_config has already merged every source
            config["ignore_config"] = True
        return can.Bus(**config)
    except (OSError, AssertionError, ImportError) as exc:  # python-can-remote asserts on a bad handshake
        raise can.CanInitializationError(f"{shown}: cannot open: {exc}") from exc
    except (TypeError, ValueError) as exc:  # an option the interface does not take, a bad value
        raise ValueError(f"{shown}: {exc}") from exc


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
