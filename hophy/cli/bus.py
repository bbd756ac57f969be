"""``hophy serve``, ``hophy agent``, ``hophy router``, ``hophy update`` and the ``--connect`` paths of query/sql.

Thin wrappers: :class:`hophy_store.service.StoreService`, :class:`agents.process.AgentProcess`,
:func:`hophy_store.service.apply_request` (the one schema for updates, whether applied to the
file or sent to a service).

Topology: ``hophy serve`` runs a Zenoh *router* session by default, so agents and one-shot
commands connect to it as *clients* and hear each other through it (two peers joined only by a
third do not, without gossip).  ``HOPHY_ZENOH_CONFIG`` names a Zenoh JSON5 file (auth, TLS)
for commands that take no ``--config``.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import click

from hophy_store.errors import InputError

from .common import emit

__all__ = ["serve", "agent", "router", "update", "query_remote", "sql_remote", "bus_config"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def bus_config(*, listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "client",
               config_file: str | None = None, connect_timeout_s: float = 2.0) -> Any:
    """A ``BusConfig`` for a command (config file: the option, else ``$HOPHY_ZENOH_CONFIG``)."""
    from hophy_store.bus_config import BusConfig

    return BusConfig.from_env(mode=mode, listen=listen, connect=connect,  # type: ignore[arg-type]
                              config_file=config_file, connect_timeout_s=connect_timeout_s)


def _logging() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


def _map_for(config: Any, store: str | None, map_name: str | None, timeout_s: float) -> str:
    if map_name:
        return map_name
    from hophy_store.service import resolve_map

    return resolve_map(config, store, timeout_s=timeout_s)


# -- serve ---------------------------------------------------------------------------------------

@click.command()
@click.argument("store", type=click.Path(dir_okay=False))
@click.option("--listen", "listen", multiple=True,
              help=f"Endpoint to listen on (repeatable; default {DEFAULT_LISTEN}).")
@click.option("--connect", "connect", multiple=True,
              help="Router/peer endpoint to dial (repeatable).")
@click.option("--mode", type=click.Choice(["router", "peer"]), default="router", show_default=True,
              help="Zenoh session mode: router relays between the agents and clients connected.")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True),
              help="Zenoh JSON5 config (authentication, TLS); the options above apply on top.")
@click.option("--map", "map_name", help="Key name to serve under (default: the store's map name).")
@click.option("--sql-max-rows", default=10_000, show_default=True,
              help="Row limit per SQL request.")
@click.option("--sql-timeout", "sql_timeout_s", default=10.0, show_default=True,
              help="Seconds per SQL request.")
@click.option("--sql-memory-mb", "sql_memory_mb", default=512, show_default=True,
              type=click.IntRange(min=64),
              help="Memory one SQL request may take (MiB); SQL runs in a child process held "
                   "to it, so a heavy SELECT is refused instead of growing the service.")
@click.option("--changelog-max", "changelog_max", default=2000, show_default=True,
              type=click.IntRange(min=1),
              help="Most change sets one changelog reply carries; an agent further behind "
                   "(after a long partition) loads a snapshot instead.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON line when ready.")
def serve(store: str, listen: tuple[str, ...], connect: tuple[str, ...], mode: str,
          config_file: str | None, map_name: str | None, sql_max_rows: int,
          sql_timeout_s: float, sql_memory_mb: int, changelog_max: int, as_json: bool) -> None:
    """Serve a store over Zenoh: changes, changelog, snapshot, updates, read-only SQL.

    The one process that writes the file; stops cleanly on Ctrl-C or SIGTERM.
    """
    from hophy_store.malloc import tune_malloc
    from hophy_store.service import StoreService

    tune_malloc()  # a long-running process: freed arrays go back to the system
    _logging()
    cfg = bus_config(listen=listen or (DEFAULT_LISTEN,), connect=connect, mode=mode,
                     config_file=config_file)
    svc = StoreService(store, cfg, map_name=map_name, sql_max_rows=sql_max_rows,
                       sql_timeout_s=sql_timeout_s, sql_memory_mb=sql_memory_mb,
                       max_changelog_entries=changelog_max)

    def ready() -> None:
        out = {"ready": True, "map": svc.map_name, "store": store, "seq": svc.seq,
               "listen": list(cfg.listen), "pid": os.getpid()}
        emit(out, as_json, lambda o: (f"serving {o['map']} ({o['store']}) at seq {o['seq']} on "
                                       f"{', '.join(o['listen'])}; Ctrl-C to stop"))

    svc.serve_forever(ready=ready)
    if not as_json:
        click.echo(f"stopped serving {store} after {svc.updates_applied} update(s)", err=True)


# -- agent ---------------------------------------------------------------------------------------

@click.command()
@click.option("--connect", "connect", multiple=True, required=True,
              help="The store service (or a router) endpoint, e.g. tcp/127.0.0.1:7447.")
@click.option("--map", "map_name", required=True, help="Map name served on the bus.")
@click.option("--agent", "agent_name", required=True, help="Agent (vehicle) name in the store.")
@click.option("--name", help="Name of this process on the bus (default: the agent name).")
@click.option("--tables", type=click.Path(dir_okay=False),
              help="Store path whose landmark tables and cost bank (hophy prepare) this machine "
                   "can read (default: the service's store file, when this machine can read it).")
@click.option("--no-tables", is_flag=True,
              help="Use no landmark tables or cost bank from disk (queries stay exact, slower).")
@click.option("--listen", "listen", multiple=True, help="Endpoint to listen on too (optional).")
@click.option("--mode", type=click.Choice(["client", "peer"]), default="client",
              show_default=True, help="Zenoh session mode (client of the service's router).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True),
              help="Zenoh JSON5 config (authentication, TLS).")
@click.option("--status-interval", "status_s", default=1.0, show_default=True,
              help="Seconds between status publications (also sent after every change).")
@click.option("--start-timeout", "start_timeout_s", default=30.0, show_default=True,
              help="Seconds to wait for the store service's first snapshot.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON line when ready.")
@click.option("--route", "route_file", type=click.Path(dir_okay=False, exists=True),
              help='Drive this route: JSON {"cells": [[row, col], ...]} on the store grid.')
@click.option("--executor", is_flag=True,
              help="Run a route executor (implied by --route): routes arrive on .../route.")
@click.option("--sim-rate", "sim_rate", default=1.0, show_default=True,
              help="Simulated seconds driven per real second.")
@click.option("--refresh-landmarks/--no-refresh-landmarks", default=None,
              help="After rain or a blockage, rebuild every landmark table on the new costs. "
                   "Default: once the context landmarks are in, in a child process, where "
                   "the tables take at most 1.25 GiB (zion-fine: all in use 16-30 s after "
                   "the change, the first half 7-9 s sooner; not zion-xl), searched with instead of the as-built ones for that context. "
                   "--refresh-landmarks: at once, in a thread, kept for when the same "
                   "context comes back. --no-refresh-landmarks: never. Queries stay exact.")
@click.option("--context-landmarks", type=click.IntRange(min=0), default=None,
              help="Landmarks computed on the new costs in the background after rain or a "
                   "blockage, in a child process, and searched with beside the tables "
                   "(default: 8 where they take at most 300 MB, as on zion-fine, where "
                   "they settle each context in 6-11 s; none on larger grids such as "
                   "zion-xl; 4 bytes per cell per landmark; 0: none).")
def agent(connect: tuple[str, ...], map_name: str, agent_name: str, name: str | None,
          tables: str | None, no_tables: bool, listen: tuple[str, ...], mode: str,
          config_file: str | None,
          status_s: float, start_timeout_s: float, as_json: bool, route_file: str | None,
          executor: bool, sim_rate: float, refresh_landmarks: bool | None,
          context_landmarks: int | None) -> None:
    """Run a planner process that follows the store service and answers path queries.

    Queries arrive on hophy/MAP/agents/NAME/query; status goes to hophy/MAP/agents/NAME/status.
    With --route or --executor it also drives a route (progress and replanning after a
    blockage on hophy/MAP/agents/NAME/progress; new routes on hophy/MAP/agents/NAME/route).
    """
    from hophy_store.malloc import tune_malloc

    tune_malloc()  # before the imports below start threads
    from agents.process import AgentProcess

    _logging()
    cfg = bus_config(listen=listen, connect=connect, mode=mode, config_file=config_file,
                     connect_timeout_s=max(2.0, min(10.0, start_timeout_s / 3)))
    from planner.planner import PlannerConfig

    if no_tables and tables:
        raise click.UsageError("--tables and --no-tables exclude each other")
    proc = AgentProcess(cfg, map_name, agent_name, name=name, tables=tables,
                        find_tables=not no_tables,
                        planner_config=PlannerConfig(
                            refresh_landmarks=refresh_landmarks,
                            **({} if context_landmarks is None
                               else {"context_landmarks": context_landmarks})),
                        status_interval_s=status_s, start_timeout_s=start_timeout_s)

    route = None
    if route_file is not None:
        from agents.execution import parse_route_request

        route = parse_route_request(Path(route_file).read_bytes()).get("cells")
        if route is None:
            raise InputError(f'route file {route_file} must hold {{"cells": [[row, col], ...]}}')
    drive = None

    def ready() -> None:
        nonlocal drive
        if route is not None or executor:
            from agents.execution import RouteExecutor

            drive = RouteExecutor(proc)
            drive.start()
            if route is not None:
                drive.set_route(route)
            drive.drive(rate=sim_rate)
        st = proc.stats()
        emit({"ready": True, **st, "executor": drive is not None}, as_json, lambda o: (
            f"agent {o['agent']} ({o['vehicle']}) following {o['map']} at seq {o['seq']}"
            f"{' with landmark tables' if o['landmarks'] else ''}"
            f"{' driving a route' if o['executor'] else ''}; Ctrl-C to stop"))

    try:
        proc.run_forever(ready=ready)
    finally:
        if drive is not None:
            drive.close()


# -- router --------------------------------------------------------------------------------------

@click.command()
@click.option("--listen", "listen", multiple=True, required=True,
              help="Endpoint to accept services, agents and clients on (repeatable), "
                   "e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7448.")
@click.option("--connect", "connect", multiple=True,
              help="Another router or a store service to join (repeatable).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True),
              help="Zenoh JSON5 config (authentication, TLS); the options above apply on top.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON line when ready.")
def router(listen: tuple[str, ...], connect: tuple[str, ...], config_file: str | None,
           as_json: bool) -> None:
    """Relay the bus between hosts: a Zenoh router that agents and services connect to.

    Carries every HOPHY key for every map without knowing them (no store, no planner): put
    one where the hosts can reach it, start `hophy serve --connect` and `hophy agent
    --connect` against it.  Stops cleanly on Ctrl-C or SIGTERM.
    """
    import threading

    from hophy_store.bus import BusRouter
    from hophy_store.endpoint import run_until_stopped

    _logging()
    cfg = bus_config(listen=listen, connect=connect, mode="router", config_file=config_file)
    with BusRouter(cfg):
        def ready() -> None:
            out = {"ready": True, "listen": list(cfg.listen), "connect": list(cfg.connect),
                   "pid": os.getpid()}
            emit(out, as_json, lambda o: (
                f"relaying on {', '.join(o['listen'])}"
                f"{' joined to ' + ', '.join(o['connect']) if o['connect'] else ''}; "
                "Ctrl-C to stop"))

        run_until_stopped(threading.Event(), ready=ready)


# -- update --------------------------------------------------------------------------------------

def _common(f: Callable) -> Callable:
    opts = [
        click.option("--connect", "connect", multiple=True,
                     help="Send through the store service at this endpoint instead of writing "
                          "the file."),
        click.option("--map", "map_name",
                     help="Map name on the bus (default: asked of the service)."),
        click.option("--config", "config_file", type=click.Path(dir_okay=False, exists=True),
                     help="Zenoh JSON5 config (authentication, TLS)."),
        click.option("--timeout", "timeout_s", default=10.0, show_default=True,
                     help="Seconds to wait for the service."),
        click.option("--json", "as_json", is_flag=True,
                     help="Print one JSON object (seq, operator, kind, nodes, edges, cells)."),
    ]
    for opt in reversed(opts):
        f = opt(f)
    return f


def _area(path: str | None) -> dict[str, Any] | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise InputError(f"area file {path} does not exist; pass a GeoJSON file in lon/lat")
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"area file {path} is not GeoJSON: {exc}") from None
    if not isinstance(obj, dict):
        raise InputError(f"area file {path} must hold a GeoJSON object (Polygon, Feature, …)")
    return obj


def _print_summary(out: dict[str, Any], as_json: bool) -> None:
    def text(o: dict[str, Any]) -> str:
        line = (f"seq {o['seq']}: {o['operator']} ({o['kind']}) changed {o['nodes']} node, "
                f"{o['edges']} edge and {o['cells']} cell rows in {o['elapsed_ms']:.1f} ms "
                f"(via {o['via']})")
        for agent, n in (o.get("agent_cells") or {}).items():
            line += (f"\n  agent {agent}: {n['impassable']} cells became impassable, "
                     f"{n['passable']} passable")
        return line

    emit(out, as_json, text)


@click.group()
@click.argument("store", type=click.Path(dir_okay=False))
@click.pass_context
def update(ctx: click.Context, store: str) -> None:
    """Apply a contextual update (rain, block, clear, agent feasibility) to STORE.

    Works on the file directly, or through a running `hophy serve` with --connect ENDPOINT
    (STORE then names the served store or map).  Prints the change set summary.
    """
    ctx.obj = {"store": store}


def _run(ctx: click.Context, request: dict[str, Any], connect: tuple[str, ...],
         map_name: str | None, config_file: str | None, timeout_s: float, as_json: bool) -> None:
    from hophy_store.service import apply_request

    out = apply_request(ctx.obj["store"], request, connect=connect, map_name=map_name,
                        config_file=config_file, timeout_s=timeout_s)
    _print_summary(out, as_json)


@update.command()
@click.option("--level", type=click.Choice(["light", "medium"]), required=True,
              help="Rain level (friction reductions per land-cover class).")
@click.option("--area", "area_file", type=click.Path(dir_okay=False),
              help="GeoJSON polygon (lon/lat) where it rains (default: the whole map).")
@click.option("--within", multiple=True, help="Extra hyperedge key, e.g. landcover=forest.")
@_common
@click.pass_context
def rain(ctx: click.Context, level: str, area_file: str | None, within: tuple[str, ...],
         connect: tuple[str, ...], map_name: str | None, config_file: str | None,
         timeout_s: float, as_json: bool) -> None:
    """Rain of a level over an area (or the whole map)."""
    req: dict[str, Any] = {"op": "rain", "level": level}
    if area_file:
        req["area"] = _area(area_file)
    if within:
        req["within"] = list(within)
    _run(ctx, req, connect, map_name, config_file, timeout_s, as_json)


@update.command()
@click.option("--area", "area_file", type=click.Path(dir_okay=False), required=True,
              help="GeoJSON polygon (lon/lat) of the blocked area.")
@click.option("--min-cells", type=int, help="Blocked cells that close a GSNode (default 4).")
@click.option("--min-fraction", type=float, help="Blocked fraction that closes it (default 0.08).")
@_common
@click.pass_context
def block(ctx: click.Context, area_file: str, min_cells: int | None, min_fraction: float | None,
          connect: tuple[str, ...], map_name: str | None, config_file: str | None,
          timeout_s: float, as_json: bool) -> None:
    """Block the cells of an area (GSNodes over the thresholds leave the abstract search)."""
    req: dict[str, Any] = {"op": "block", "area": _area(area_file)}
    if min_cells is not None:
        req["min_cells"] = min_cells
    if min_fraction is not None:
        req["min_fraction"] = min_fraction
    _run(ctx, req, connect, map_name, config_file, timeout_s, as_json)


@update.command()
@click.option("--what", type=click.Choice(["all", "rain", "block"]), default="all",
              show_default=True, help="Clear rain, blockages or both.")
@click.option("--area", "area_file", type=click.Path(dir_okay=False),
              help="GeoJSON polygon (lon/lat) to clear (default: everywhere).")
@_common
@click.pass_context
def clear(ctx: click.Context, what: str, area_file: str | None, connect: tuple[str, ...],
          map_name: str | None, config_file: str | None, timeout_s: float,
          as_json: bool) -> None:
    """Back to the dry and/or unblocked state."""
    req: dict[str, Any] = {"op": "clear", "what": what}
    if area_file:
        req["area"] = _area(area_file)
    _run(ctx, req, connect, map_name, config_file, timeout_s, as_json)


@update.command("agent")
@click.option("--agent", "agent_name", required=True, help="Agent whose feasibility changes.")
@click.option("--feasible/--infeasible", required=True, help="Open or close the selection.")
@click.option("--area", "area_file", type=click.Path(dir_okay=False),
              help="GeoJSON polygon (lon/lat): the GSNodes touching it.")
@click.option("--within", multiple=True, help="Hyperedge key(s), e.g. landcover=wetland.")
@_common
@click.pass_context
def agent_feasibility(ctx: click.Context, agent_name: str, feasible: bool,
                      area_file: str | None, within: tuple[str, ...], connect: tuple[str, ...],
                      map_name: str | None, config_file: str | None, timeout_s: float,
                      as_json: bool) -> None:
    """Close (--infeasible) or reopen (--feasible) GSNodes for one agent.

    The agent's routes then stay out of the cells of closed GSNodes; other agents are
    unaffected.  Reopening never opens a class the agent may not enter.  Select the GSNodes
    touching --area and/or the members of --within hyperedges.
    """
    req: dict[str, Any] = {"op": "agent", "agent": agent_name, "feasible": feasible}
    if area_file:
        req["area"] = _area(area_file)
    if within:
        req["within"] = list(within)
    _run(ctx, req, connect, map_name, config_file, timeout_s, as_json)


# -- remote query / sql (called by `hophy query/sql --connect`) ----------------------------------

def query_remote(connect: Sequence[str], store: str, pairs: Sequence[tuple[Any, Any]], *,
                 crs: str, agent: str, method: str, time_limit_s: float | None,
                 timeout_s: float = 30.0) -> list[dict[str, Any]]:
    """Ask the agent process ``agent`` (through the service at ``connect``) for each pair;
    returns ``Path.to_dict()`` results with the agent's ``seq`` added."""
    from agents.process import AgentClient

    cfg = bus_config(connect=connect, connect_timeout_s=5.0)
    name = _map_for(cfg, store, None, min(timeout_s, 10.0))
    out = []
    with AgentClient(cfg, name, timeout_s=timeout_s) as client:
        for s, g in pairs:
            r = client.query(agent, s, g, crs=crs, method=method, time_limit_s=time_limit_s)
            out.append({**r["path"], "seq": r["seq"], "process": r["agent"]})
    return out


def sql_remote(connect: Sequence[str], store: str, query: str, *, max_rows: int,
               timeout_s: float) -> dict[str, Any]:
    """Run one read-only SELECT through the service; ``{"columns", "rows"}``."""
    from hophy_store.bus import BusClient

    cfg = bus_config(connect=connect, connect_timeout_s=5.0)
    name = _map_for(cfg, store, None, 10.0)
    body = json.dumps({"sql": query, "max_rows": max_rows, "timeout_s": timeout_s}).encode()
    with BusClient(cfg, name, timeout_s=timeout_s + 10.0) as client:
        return json.loads(client.sql(body))
