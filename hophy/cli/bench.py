"""``hophy bench``: the paper's evaluation (tables, JSON and figures) from the command line.

Thin wrappers over ``benchmarks/harness.py`` of a source checkout (the benchmarks are not
part of the installed package).
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

import click

from hophy_store.errors import InputError

from .mission import bench_mission

_EXPERIMENTS = ("paths", "replan", "init", "ablation", "scaling")


def _harness() -> ModuleType:
    folder = Path(__file__).resolve().parents[2] / "benchmarks"
    if not (folder / "harness.py").is_file():
        raise InputError(f"the benchmark harness is not at {folder / 'harness.py'}; `hophy bench` "
                         "runs from a HOPHY source checkout")
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))
    return importlib.import_module("harness")


@click.group()
def bench() -> None:
    """Benchmarks of the paper's §V: HOPHY against A*, CLEAR, PRM+A*, RRT*, RRT-Connect."""


def _options(f):
    f = click.option("--maps", default="gardiner,zion", show_default=True,
                     help="Comma-separated shipped maps (e.g. gardiner,zion,rainier,zion-fine).")(f)
    f = click.option("--pairs", default=90, show_default=True, type=click.IntRange(min=1),
                     help="Distance-stratified start-goal pairs per map (replanning: a third).")(f)
    f = click.option("--seed", default=0, show_default=True, help="Pair and RRT seed.")(f)
    f = click.option("--agent", default="jackal", show_default=True, help="Agent name.")(f)
    f = click.option("--scale", default=1.0, show_default=True,
                     type=click.FloatRange(0.0, 1.0, min_open=True),
                     help="Shrink repetitions and sweep sizes (CI: 0.1).")(f)
    f = click.option("--out", "out_dir", default="results", show_default=True,
                     type=click.Path(file_okay=False), help="Results folder (JSON + PNG).")(f)
    f = click.option("--cache", "cache_dir", type=click.Path(file_okay=False),
                     help="Folder for the stores built for the benchmark (default OUT/stores).")(f)
    return f


def _run(experiments: tuple[str, ...], maps: str, pairs: int, seed: int, agent: str,
         scale: float, out_dir: str, cache_dir: str | None) -> None:
    h = _harness()
    names = tuple(m.strip() for m in maps.split(",") if m.strip())
    if not names:
        raise click.BadParameter("give at least one map", param_hint="--maps")
    opts = h.RunOptions(maps=names, pairs=pairs, seed=seed, agent=agent, out=Path(out_dir),
                        cache=Path(cache_dir) if cache_dir else None, scale=scale)
    h.run(experiments, opts, echo=click.echo)


def _command(name: str, doc: str) -> None:
    @bench.command(name, help=doc)
    @_options
    def cmd(**kw) -> None:
        _run((name,) if name != "all" else _EXPERIMENTS, **kw)


_command("paths", "Path planning table: success, Δcost %, Δlength %, query ms per method; "
                  "query time vs path length figure.")
_command("replan", "Replanning under light rain, medium rain and a blockage: update and query "
                   "ms for A*, CLEAR, PRM+A*, HOPHY; speed-quality figure.")
_command("init", "Initialization time per method and map, and init ÷ mean HOPHY query.")
_command("ablation", "Coarse routing on/off (GSNode search ms); indexed dispatch vs full scan.")
_command("scaling", "Update time vs affected GSNodes 16 … 4096 (log-log slope, R²).")
_command("all", "Every experiment above, in one run.")
bench.add_command(bench_mission)


@bench.command("contexts")
@click.option("--map", "map_name", default="zion-fine", show_default=True, help="Shipped map.")
@click.option("--agent", default="jackal", show_default=True, help="Agent name.")
@click.option("--pairs", default=21, show_default=True, type=click.IntRange(min=3),
              help="Seeded pairs asked after each change (a third short, medium, long).")
@click.option("--seed", default=0, show_default=True, help="Pair seed.")
@click.option("--no-agent", is_flag=True, help="Skip the agent-process part.")
@click.option("--cache", "cache_dir", default="results/stores", show_default=True,
              type=click.Path(file_okay=False), help="Folder for the benchmark's store.")
@click.option("--out", default="results/contexts.json", show_default=True,
              type=click.Path(dir_okay=False), help="JSON results file.")
@click.option("--active-landmarks", type=click.IntRange(min=1), default=None,
              help="Landmarks that bound each query's cells (default: the planner's).")
@click.option("--context-landmarks", type=click.IntRange(min=0), default=None,
              help="Landmarks computed on each context's costs in the background, and time "
                   "how long until the queries settle (default: the planner's, 8 where they "
                   "take at most 300 MB; 0: none).")
@click.option("--refresh", is_flag=True,
              help="Rebuild every landmark table on each context's costs at each change, in "
                   "a thread, instead, and time how long until the queries settle.")
@click.option("--no-context-tables", is_flag=True,
              help="No context tables (every table rebuilt on the context's costs in a child "
                   "process after its context landmarks; default: where they fit).")
@click.option("--timeline", type=click.FloatRange(min=0.0), default=0.0, metavar="S",
              help="While each change's background work runs, ask the pairs over and over, "
                   "one every S seconds, and report them by the tables they used (it then "
                   "settles later; 0: off).")
def bench_contexts(map_name: str, agent: str, pairs: int, seed: int, no_agent: bool,
                   cache_dir: str, out: str, active_landmarks: int | None,
                   context_landmarks: int | None, refresh: bool,
                   no_context_tables: bool, timeline: float) -> None:
    """The moments users meet: a cold process, `hophy query`, an agent's first answer, and
    every context right after its change (rain, area rain, a blockage, each clear), checked
    against the full-grid oracle."""
    _harness()  # the benchmarks folder on sys.path, or a clear error
    script = importlib.import_module("bench_contexts")
    argv = ["--map", map_name, "--agent", agent, "--pairs", str(pairs), "--seed", str(seed),
            "--store-dir", cache_dir, "--out", out] + (["--no-agent"] if no_agent else [])
    if active_landmarks is not None:
        argv += ["--active-landmarks", str(active_landmarks)]
    if context_landmarks is not None:
        argv += ["--context-landmarks", str(context_landmarks)]
    if refresh:
        argv.append("--refresh")
    if no_context_tables:
        argv.append("--no-context-tables")
    if timeline:
        argv += ["--timeline", str(timeline)]
    raise SystemExit(script.main(argv))


@bench.command("scale")
@click.option("--maps", default="gardiner,zion,zion-fine,zion-xl", show_default=True,
              help="Comma-separated shipped maps.")
@click.option("--agent", default="jackal", show_default=True, help="Agent name.")
@click.option("--landmarks", default=32, show_default=True, type=click.IntRange(min=1),
              help="Landmark tables per agent.")
@click.option("--pairs", default=21, show_default=True, type=click.IntRange(min=3),
              help="Seeded query pairs per map (a third short, medium, long).")
@click.option("--seed", default=0, show_default=True, help="Pair seed.")
@click.option("--mem-cap-gb", default=12.0, show_default=True, type=click.FloatRange(min=1.0),
              help="Stop a stage whose process grows past this resident size.")
@click.option("--store-dir", default="results/stores", show_default=True,
              type=click.Path(file_okay=False),
              help="Folder of the stores; one already there (with the agent's bank and tables) "
                   "is reused and its build figures read from its earlier build record.")
@click.option("--out", default="results/scale.json", show_default=True,
              type=click.Path(dir_okay=False), help="JSON results file (the figure beside it).")
def bench_scale(maps: str, agent: str, landmarks: int, pairs: int, seed: int,
                mem_cap_gb: float, store_dir: str, out: str) -> None:
    """Build time, peak memory per stage, bytes per cell on disk, a service's and a planner's
    memory and query time against cell count, with log-log slopes; every query checked
    against the full-grid oracle."""
    _harness()  # the benchmarks folder on sys.path, or a clear error
    script = importlib.import_module("bench_scale")
    argv = ["--maps", maps, "--agent", agent, "--landmarks", str(landmarks), "--pairs",
            str(pairs), "--seed", str(seed), "--mem-cap-gb", str(mem_cap_gb), "--store-dir",
            store_dir, "--out", out]
    raise SystemExit(script.main(argv))
