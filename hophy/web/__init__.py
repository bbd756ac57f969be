"""The live operator view in the browser (``hophy web``).

A Starlette app (:mod:`hophy.web.app`) served by uvicorn over one map: a store file read-only
(:class:`~hophy.web.sources.FileSource`) or a running store service followed over the bus
(:class:`~hophy.web.sources.BusSource`).  The page (``hophy/web/static/``) is plain HTML, CSS
and JavaScript that loads nothing from elsewhere.  ``docs/web.md`` documents the API, the
live feed and the secret.
"""

from __future__ import annotations

import secrets
import socket
from typing import Any, Callable

from hophy_store.errors import InputError

from .app import create_app, is_loopback
from .sources import BusSource, FileSource, Source

__all__ = ["serve", "create_app", "is_loopback", "new_token", "FileSource", "BusSource", "Source",
           "bind"]


def new_token() -> str:
    """A fresh secret (URL-safe, 128 bits)."""
    return secrets.token_urlsafe(16)


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host``:``port`` (0: a free port); ``InputError`` naming
    the fix when the address is taken or not this machine's."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise InputError(f"--host {host!r} is not an address of this machine ({exc.strerror}); "
                         "use 127.0.0.1, 0.0.0.0 or one of its interface addresses") from None
    family, _type, _proto, _name, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise InputError(f"cannot listen on {host}:{port}: {exc.strerror}; choose another "
                         "--port (0 picks a free one) or stop what uses it") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def serve(source: Source, sock: socket.socket, *, token: str | None,
          ready: Callable[[str], None] | None = None, log_level: str = "warning") -> None:
    """Serve the view of an open ``source`` on a bound ``sock`` until SIGINT/SIGTERM.

    ``ready(url)`` is called once the socket listens (the URL to open, with the secret)."""
    import uvicorn

    host, port = sock.getsockname()[:2]
    allowed = None
    if token is None:
        if not is_loopback(host):
            raise InputError("a view on a non-loopback address needs a secret")
        allowed = {f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]", str(host))}
    app = create_app(source, token=token, allowed_hosts=allowed)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    shown = f"[{shown}]" if ":" in shown else shown
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    config: Any = uvicorn.Config(app, log_level=log_level, lifespan="off", ws="none",
                                 timeout_graceful_shutdown=2, access_log=False)
    server = uvicorn.Server(config)
    if ready is not None:
        ready(url)
    server.run(sockets=[sock])
