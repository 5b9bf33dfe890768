"""A python-can-remote server on loopback (127.0.0.1), for several OS processes without kernel CAN."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
import weakref
from typing import Any, Self

from cangrip.dbc.transport import parse_bus_spec

__all__ = [
    "RemoteServerHandle",
    "start_remote_server",
]

class RemoteServerHandle:
    """A running python-can-remote server bound to 127.0.0.1; ``stop()`` ends it and all its threads."""

    def __init__(self, server: Any, thread: threading.Thread) -> None:
        self._server = server
        self._thread = thread
        #: TCP port the server listens on (useful when started with port 0).
        self.port: int = int(server.server_port)
        #: URL for clients, e.g. ``ws://127.0.0.1:54701/``.
        self.url: str = f"ws://127.0.0.1:{self.port}/"
        #: Bus spec for ``make_bus``.
        self.spec: str = f"remote:{self.url}"

    def stop(self, timeout_s: float = 3.0) -> None:
        """Stop serving, disconnect remaining clients, join every server thread (at most ~timeout_s)."""
        srv = self._server
        if self._thread.is_alive():
            srv.shutdown()
            self._thread.join(timeout_s)
        for sock in list(srv.open_requests):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        deadline = time.monotonic() + timeout_s
        for t in list(srv.handler_threads):
            t.join(max(0.0, deadline - time.monotonic()))
        srv.server_close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_remote_server(port: int = 0, channel_spec: str = "virtual:remote") -> RemoteServerHandle:
    """Start a python-can-remote websocket server on 127.0.0.1:port serving the bus named by channel_spec.

    Each client gets its own bus on the server's side (for ``virtual``: one bus per client on the same
    channel, so clients see each other's frames but not their own). ``port=0`` picks a free port.

    :raises ValueError: bad channel_spec or port.
    """
    from can_remote.server import RemoteServer  # optional dependency (python-can-remote)

    if not 0 <= port < 65536:
        raise ValueError(f"start_remote_server: port {port} out of range 0-65535")
    config = parse_bus_spec(channel_spec)
    if config["interface"] == "remote":
        raise ValueError(f"start_remote_server: channel spec {channel_spec!r} cannot itself be remote")
    if config["interface"] == "virtual":  # the project's in-process channel: make_bus("virtual:ch") sees it
        config = {"interface": "cangrip", "channel": config["channel"], "ignore_config": True}
    else:  # exactly the spec's bus, not merged with python-can's configuration
        config["ignore_config"] = True

    class _TrackedServer(RemoteServer):
        """RemoteServer that remembers its handler threads and client sockets so stop() can join them."""

        def process_request(self, request: Any, client_address: Any) -> None:
            t = threading.Thread(
                target=self._handle, args=(request, client_address), daemon=True, name="can-remote-client"
            )
            self.handler_threads.add(t)
            self.open_requests.add(request)
            t.start()

        def _handle(self, request: Any, client_address: Any) -> None:
            try:
                self.finish_request(request, client_address)
            except Exception:  # a client that breaks the protocol must not kill the server
                self.handle_error(request, client_address)
            finally:
                self.open_requests.discard(request)
                self.shutdown_request(request)

        def handle_error(self, request: Any, client_address: Any) -> None:
            pass  # the stdlib prints a traceback to stderr; a dropped client is normal here

    # python-can-remote passes its server config to can.interface.Bus(**config)
    try:
        server = _TrackedServer("127.0.0.1", port, **config)
    except OSError as exc:
        text = f"start_remote_server: cannot listen on 127.0.0.1:{port}: {exc.strerror}"
        raise OSError(exc.errno, text) from exc
    server.handler_threads = weakref.WeakSet()  # set before serve_forever starts taking requests
    server.open_requests = set()
    thread = threading.Thread(
        target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True, name="can-remote-server"
    )
    thread.start()
    return RemoteServerHandle(server, thread)
