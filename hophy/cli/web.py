"""``hophy web``: the live operator view in the browser — a thin wrapper over :mod:`hophy.web`."""

from __future__ import annotations

import os
import socket
import sys

import click

from hophy_store.errors import InputError

from .common import emit

__all__ = ["web"]

TOKEN_ENV = "HOPHY_WEB_TOKEN"


@click.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--connect", "connect", multiple=True,
              help="Follow the store service at this endpoint (repeatable) instead of reading "
                   "the file; operator actions need it. STORE then names the served store or map.")
@click.option("--map", "map_name", help="Map name on the bus (default: asked of the service).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True),
              help="Zenoh JSON5 config (authentication, TLS) for --connect.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on. Any address but a loopback one needs a secret.")
@click.option("--port", default=8080, show_default=True, type=click.IntRange(0, 65535),
              help="Port to listen on (0: a free one).")
@click.option("--token", help=f"The secret operators need (default: ${TOKEN_ENV}; on a "
                              "non-loopback --host one is generated and printed once).")
@click.option("--timeout", "timeout_s", default=10.0, show_default=True,
              help="Seconds to wait for the store service.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON line when ready.")
def web(store: str, connect: tuple[str, ...], map_name: str | None, config_file: str | None,
        host: str, port: int, token: str | None, timeout_s: float, as_json: bool) -> None:
    """Serve a live map of STORE in the browser: terrain, agents, routes, change sets.

    Without --connect the store file is shown read-only (routes and SQL only).  With
    --connect ENDPOINT it follows the running `hophy serve` there: change sets, agents'
    status and progress arrive live, and operators can block, rain and clear through the
    service.  Stops on Ctrl-C.
    """
    import importlib.util
    import logging

    missing = [m for m in ("starlette", "uvicorn") if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(f"hophy web needs {' and '.join(missing)}: install the web extra "
                         "with `pip install -e \".[web]\"` (or `pip install hophy[web]`)")
    from hophy.web import BusSource, FileSource, bind, is_loopback, new_token, serve

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    token = token or os.environ.get(TOKEN_ENV) or None
    if token is not None and len(token) < 8:
        raise InputError("--token must be at least 8 characters; leave it out to have one "
                         "generated")
    generated = False
    if token is None and not is_loopback(host):
        token, generated = new_token(), True
    sock = bind(host, port)
    if connect:
        from .bus import bus_config

        source = BusSource(bus_config(connect=connect, config_file=config_file), store,
                           map_name=map_name, timeout_s=timeout_s)
    else:
        if map_name or config_file:
            sock.close()
            raise click.UsageError("--map and --config need --connect")
        source = FileSource(store)
    try:
        source.open()
    except BaseException:
        sock.close()
        raise

    def ready(url: str) -> None:
        out = {"ready": True, "url": url, "map": source.layers.map_name, "mode": source.mode,
               "seq": source.seq, "pid": os.getpid(), "secret": token is not None,
               "generated_secret": generated}
        emit(out, as_json, lambda o: (
            f"hophy web: {o['map']} ({'following the service' if o['mode'] == 'bus' else 'read-only file'}"
            f", seq {o['seq']}) at {o['url']}"
            + (f"\n  listening on every address: from other machines use this machine's name "
               f"or address in place of 127.0.0.1 ({socket.gethostname()})"
               if host in ("0.0.0.0", "::") else "")
            + ("\n  the secret above was generated for this run; give --token to choose one"
               if o["generated_secret"] else "") + "\n  Ctrl-C to stop"))
        sys.stdout.flush()

    try:
        serve(source, sock, token=token, ready=ready)
    finally:
        source.close()
        sock.close()
