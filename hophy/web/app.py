"""The operator view's HTTP server: the page, its JSON API and the live feed (Starlette).

Endpoints (all JSON unless said; errors are ``{"error": "<class>", "message": "…"}``):

=========================  ==================================================================
``GET /``                  the page (``?token=…`` sets the secret's cookie, then redirects)
``GET /static/<file>``     the page's script and style sheet
``GET /api/info``          map, grid, lon/lat lattice, seq, agents, methods, mode
``GET /api/layer/<name>``  PNG: landcover, grade (hillshaded), gsnodes, coarse, blocked
``GET /api/change/<seq>``  PNG overlay of what change set ``seq`` touched
``GET /api/route``         ``?start=X,Y&goal=X,Y&agent=A[&method=M][&min_seq=N]``: the object
                           ``hophy query --json`` prints (X,Y = column,row)
``GET /api/changes``       the recent change sets
``POST /api/update``       an operator action (the service's update schema; ``area_cells``
                           takes a polygon in cell coordinates); its change set summary
``POST /api/sql``          ``{"sql": "SELECT …"}``: ``{"columns", "rows"}``
``POST /api/mission``      ``{"team": "jackal:1,warthog:1", "tasks": 4, "seed": 0}``: a plan
``GET /api/mission``       ``{"mission": …}``: the last plan made here (null before one)
``POST /api/mission/drive`` ``{}``: hand its routes to the agents' route executors (bus)
``GET /api/events``        the live feed (server-sent events, see ``docs/web.md``)
=========================  ==================================================================

With a secret (``token``), every ``/api/`` request must carry it: the cookie the page gets
from ``/?token=…``, or ``Authorization: Bearer …``.  Without one (the loopback default) the
server only answers requests whose ``Host`` names a loopback address, so a page of another
site cannot reach it through DNS rebinding.  POSTs must be JSON and, when the browser sends
an ``Origin``, come from the page's own origin.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import math
import threading
import time
from importlib import resources
from typing import Any, Awaitable, Callable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import JSONResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Route

from hophy_store.errors import HophyError, InputError, NotFoundError, ReadOnlyError

from . import images
from .sources import Source

__all__ = ["create_app", "COOKIE", "STATIC_FILES", "is_loopback", "MAX_BODY_BYTES"]

logger = logging.getLogger(__name__)

COOKIE = "hophy_web_token"
STATIC_FILES = {"app.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}
#: Largest request body accepted (a drawn polygon, an SQL query, a mission request).
MAX_BODY_BYTES = 256 * 1024
MAX_MISSION_TASKS = 12
MAX_MISSION_AGENTS = 4
_KEEPALIVE_S = 15.0
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
        "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")


def is_loopback(host: str) -> bool:
    """True for a loopback address or ``localhost`` (no secret needed there)."""
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _static(name: str) -> bytes:
    return resources.files("hophy.web").joinpath("static", name).read_bytes()


def _error(exc: BaseException) -> JSONResponse:
    from hophy_store.bus import BusTimeoutError, RemoteError

    remote = getattr(exc, "remote_type", "") if isinstance(exc, RemoteError) else ""
    if isinstance(exc, ReadOnlyError) or remote == "ReadOnlyError":
        status = 403
    elif isinstance(exc, NotFoundError):
        status = 404
    elif isinstance(exc, BusTimeoutError):
        status = 504
    elif isinstance(exc, (InputError, RemoteError, ValueError)):
        status = 400
    else:
        status = 500
    message = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
    if isinstance(exc, RemoteError) and getattr(exc, "remote_message", ""):
        message = exc.remote_message
    return JSONResponse({"error": remote or type(exc).__name__, "message": message},
                        status_code=status)


def _json(obj: Any, status: int = 200) -> Response:
    def default(o: Any) -> Any:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        return str(o)

    text = json.dumps(obj, default=default, allow_nan=False) if _finite(obj) else \
        json.dumps(_nan_to_null(obj), default=default)
    return Response(text, status_code=status, media_type="application/json")


def _finite(obj: Any) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return all(_finite(v) for v in obj)
    return True


def _nan_to_null(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_null(v) for v in obj]
    return obj


def _point(text: str | None, what: str) -> tuple[float, float]:
    """``X,Y`` (column,row) -> (row, col), as ``hophy query --crs cell`` reads it."""
    from planner.coords import _pair

    if text is None:
        raise InputError(f"give {what}=X,Y (column,row), e.g. {what}=20,30")
    x, y = _pair(text, what)
    return (y, x)


class _Web:
    """The handlers, bound to one source and one secret."""

    def __init__(self, source: Source, token: str | None, allowed_hosts: set[str] | None) -> None:
        self.source = source
        self.token = token
        self.allowed_hosts = allowed_hosts
        self.cache = images.ImageCache()
        self.mission: dict[str, Any] | None = None
        self._mission_lock = threading.Lock()

    # -- checks ---------------------------------------------------------------------------------
    def _authorised(self, request: Request) -> bool:
        if self.token is None:
            return True
        given = request.cookies.get(COOKIE)
        auth = request.headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            given = auth[7:].strip()
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())

    def _refusal(self, request: Request, *, post: bool = False) -> Response | None:
        if self.allowed_hosts is not None:
            host = request.headers.get("host", "")
            if host.lower() not in self.allowed_hosts:
                return JSONResponse({"error": "Forbidden", "message":
                                     f"Host {host!r} is not this server's loopback address; "
                                     "open the view at the address `hophy web` printed"},
                                    status_code=403)
        if not self._authorised(request):
            return JSONResponse({"error": "Unauthorized", "message":
                                 "this view needs its secret: open the address `hophy web` "
                                 "printed (…/?token=SECRET), or send 'Authorization: Bearer "
                                 "SECRET'"}, status_code=401)
        if post:
            ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
            if ctype != "application/json":
                return JSONResponse({"error": "UnsupportedMediaType", "message":
                                     "send the request body as JSON (Content-Type: "
                                     "application/json)"}, status_code=415)
            origin = request.headers.get("origin")
            if origin and origin != "null":
                host = request.headers.get("host", "")
                if origin.split("://", 1)[-1].lower() != host.lower():
                    return JSONResponse({"error": "Forbidden", "message":
                                         f"a request from {origin!r} may not act on this view"},
                                        status_code=403)
        return None

    def guarded(self, fn: Callable[[Request], Awaitable[Response]], *, post: bool = False
                ) -> Callable[[Request], Awaitable[Response]]:
        async def handler(request: Request) -> Response:
            refused = self._refusal(request, post=post)
            if refused is not None:
                return refused
            try:
                return await fn(request)
            except HophyError as exc:
                return _error(exc)
            except (ValueError, KeyError) as exc:
                return _error(exc)
            except Exception as exc:  # noqa: BLE001 - one request failing must not stop the view
                logger.exception("request %s failed", request.url.path)
                return _error(exc)
        return handler

    async def _body(self, request: Request) -> Any:
        raw = await request.body()
        if len(raw) > MAX_BODY_BYTES:
            raise InputError(f"request body of {len(raw)} bytes is over the limit of "
                             f"{MAX_BODY_BYTES}; draw a simpler polygon")
        try:
            return json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise InputError(f"request body is not JSON ({exc})") from None

    # -- the page -------------------------------------------------------------------------------
    async def page(self, request: Request) -> Response:
        given = request.query_params.get("token")
        if given is not None and self.token is not None:
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                return Response("wrong secret: open the address `hophy web` printed\n",
                                status_code=401, media_type="text/plain")
            resp = RedirectResponse("/", status_code=303)
            resp.set_cookie(COOKIE, self.token, httponly=True, samesite="strict", path="/")
            return resp
        return Response(_static("index.html"), media_type="text/html; charset=utf-8",
                        headers={"Content-Security-Policy": _CSP, "Cache-Control": "no-store",
                                 "X-Content-Type-Options": "nosniff",
                                 "Referrer-Policy": "no-referrer"})

    async def static(self, request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return JSONResponse({"error": "NotFound", "message": f"no static file {name!r}"},
                                status_code=404)
        return Response(_static(name), media_type=STATIC_FILES[name],
                        headers={"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"})

    # -- API --------------------------------------------------------------------------------------
    async def info(self, request: Request) -> Response:
        return _json(await run_in_threadpool(self.source.info))

    async def layer(self, request: Request) -> Response:
        name = request.path_params["name"].removesuffix(".png")
        src = self.source
        if name in images.BASE_LAYERS:
            key = (name, src.version)
            data = await run_in_threadpool(self.cache.get, key,
                                           lambda: images.base_png(src.layers, name))
        elif name in ("gsnodes", "coarse"):
            key = (name, src.version)
            data = await run_in_threadpool(self.cache.get, key,
                                           lambda: images.overlay(src.layers, name))
        elif name == "blocked":
            seq, blocked = src.blocked()
            data = await run_in_threadpool(self.cache.get, ("blocked", src.version, seq),
                                           lambda: images.blocked_png(src.layers, blocked))
        else:
            raise NotFoundError(f"no layer {name!r}; choose one of "
                                f"{', '.join(images.BASE_LAYERS + images.OVERLAYS)}")
        return Response(data, media_type="image/png", headers={"Cache-Control": "no-cache"})

    async def change_image(self, request: Request) -> Response:
        text = request.path_params["seq"].removesuffix(".png")
        try:
            seq = int(text)
        except ValueError:
            raise InputError(f"change set seq must be an integer, got {text!r}") from None
        src = self.source

        def make() -> bytes:
            return images.highlight_png(src.layers, src.highlight(seq))

        data = await run_in_threadpool(self.cache.get, ("change", src.version, seq), make)
        return Response(data, media_type="image/png", headers={"Cache-Control": "no-cache"})

    async def changes(self, request: Request) -> Response:
        return _json({"seq": self.source.seq, "changes": list(self.source.events.changes)})

    async def route(self, request: Request) -> Response:
        q = request.query_params
        unknown = sorted(set(q) - {"start", "goal", "agent", "method", "min_seq"})
        if unknown:
            raise InputError(f"unknown parameter(s) {unknown}; use start, goal, agent, method, "
                             "min_seq")
        start, goal = _point(q.get("start"), "start"), _point(q.get("goal"), "goal")
        agent = q.get("agent")
        if not agent:
            raise InputError(f"give agent=NAME; agents: {self.source.route_agents()}")
        method = q.get("method", "hophy")
        from planner.methods import get_method

        get_method(method)
        try:
            min_seq = int(q.get("min_seq", "0"))
        except ValueError:
            raise InputError("min_seq must be an integer") from None
        out = await run_in_threadpool(self.source.route, start, goal, agent, method, min_seq)
        return _json(out)

    async def update(self, request: Request) -> Response:
        body = await self._body(request)
        out = await run_in_threadpool(self.source.update, body)  # a file source refuses
        return _json(out)

    async def sql(self, request: Request) -> Response:
        body = await self._body(request)
        if not isinstance(body, dict) or set(body) != {"sql"}:
            raise InputError('send {"sql": "SELECT …"} (one read-only SELECT)')
        t0 = time.perf_counter()
        out = await run_in_threadpool(self.source.sql, body["sql"])
        out["ms"] = round(1000 * (time.perf_counter() - t0), 1)
        return _json(out)

    async def mission_get(self, request: Request) -> Response:
        return _json({"mission": self.mission})

    async def mission_post(self, request: Request) -> Response:
        body = await self._body(request)
        team, n, seed = _mission_request(body)
        if not self._mission_lock.acquire(blocking=False):
            raise InputError("a mission is being planned; wait for it")
        try:
            out = await run_in_threadpool(self._plan, team, n, seed)
        finally:
            self._mission_lock.release()
        self.mission = out
        self.source.events.publish("mission", {"makespan_s": out["makespan_s"],
                                               "n_tasks": out["n_tasks"], "team": team})
        return _json(out)

    async def mission_drive(self, request: Request) -> Response:
        body = await self._body(request)
        if body != {}:
            raise InputError("send {} to drive the last mission planned here")
        if self.mission is None:
            raise NotFoundError("no mission planned yet: plan one first")
        out = await run_in_threadpool(self.source.drive, self.mission)
        return _json(out)

    def _plan(self, team: str, n: int, seed: int) -> dict[str, Any]:
        from agents.mission.run import run_mission

        out = run_mission(self.source.mission_source(), team, tasks=None, n_random=n,
                          seed=seed, service_s=0.0, return_to_depot=False, runs=3,
                          threads=1, with_paths=True)
        out["team"] = team
        out["seq"] = self.source.seq
        return out

    async def events(self, request: Request) -> Response:
        src = self.source
        queue = src.events.subscribe()
        hello = await run_in_threadpool(src.info)

        async def stream() -> Any:
            try:
                yield _sse("hello", hello)
                for kind, data in src.events.replay():
                    yield _sse(kind, data)
                while not src.events.closed:
                    try:
                        kind, data = await asyncio.wait_for(queue.get(), _KEEPALIVE_S)
                    except asyncio.TimeoutError:
                        yield ": keep-alive\n\n"
                        continue
                    if kind == "closing":
                        yield _sse("closing", {"message": "the view is shutting down"})
                        return
                    yield _sse(kind, data)
            finally:
                src.events.unsubscribe(queue)

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


def _sse(kind: str, data: dict[str, Any]) -> str:
    text = json.dumps(_nan_to_null(data), default=str)
    return f"event: {kind}\ndata: {text}\n\n"


def _mission_request(body: Any) -> tuple[str, int, int]:
    if not isinstance(body, dict):
        raise InputError('send {"team": "jackal:1,warthog:1", "tasks": 4, "seed": 0}')
    unknown = sorted(set(body) - {"team", "tasks", "seed"})
    if unknown:
        raise InputError(f"unknown key(s) {unknown}; allowed: team, tasks, seed")
    team, n, seed = body.get("team", "jackal:1,warthog:1"), body.get("tasks", 4), body.get("seed", 0)
    if not isinstance(team, str) or not team.strip() or len(team) > 200:
        raise InputError("team must be TYPE:COUNT,... e.g. jackal:1,warthog:1")
    from agents.mission.plan import parse_team

    members = parse_team(team)
    if sum(c for _, c in members) > MAX_MISSION_AGENTS:
        raise InputError(f"a mission from the page has at most {MAX_MISSION_AGENTS} agents; use "
                         "`hophy mission` for larger teams")
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_MISSION_TASKS:
        raise InputError(f"tasks must be an integer from 1 to {MAX_MISSION_TASKS} (random tasks); "
                         "use `hophy mission` for more")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 31:
        raise InputError("seed must be a non-negative integer")
    return team, n, seed


def create_app(source: Source, *, token: str | None = None,
               allowed_hosts: set[str] | None = None) -> Starlette:
    """The ASGI app of the view over an open ``source``.

    ``token`` is the secret every ``/api/`` request must carry (None: none needed);
    ``allowed_hosts`` the ``Host`` header values accepted (None: any)."""
    web = _Web(source, token, allowed_hosts)
    g = web.guarded
    routes = [
        Route("/", web.page, methods=["GET"]),
        Route("/static/{name}", web.static, methods=["GET"]),
        Route("/favicon.ico", lambda _r: Response(status_code=204), methods=["GET"]),
        Route("/api/info", g(web.info), methods=["GET"]),
        Route("/api/layer/{name}", g(web.layer), methods=["GET"]),
        Route("/api/change/{seq}", g(web.change_image), methods=["GET"]),
        Route("/api/changes", g(web.changes), methods=["GET"]),
        Route("/api/route", g(web.route), methods=["GET"]),
        Route("/api/update", g(web.update, post=True), methods=["POST"]),
        Route("/api/sql", g(web.sql, post=True), methods=["POST"]),
        Route("/api/mission", g(web.mission_get), methods=["GET"]),
        Route("/api/mission", g(web.mission_post, post=True), methods=["POST"]),
        Route("/api/mission/drive", g(web.mission_drive, post=True), methods=["POST"]),
        Route("/api/events", g(web.events), methods=["GET"]),
    ]
    app = Starlette(routes=routes)
    app.state.web = web
    return app
