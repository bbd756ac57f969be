"""The ``hophy`` command line: one thin command per library call.

No library module imports this package; each command module defines its commands and this
module attaches them to the ``hophy`` group.
"""

from __future__ import annotations

import click

from .common import HophyGroup

__all__ = ["main"]


@click.group(cls=HophyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option("0.1.0", prog_name="hophy")
def main() -> None:
    """HOPHY: hierarchical off-road path and mission planning over real terrain."""


def _attach() -> None:
    from . import bench, bus, demo, mission, model, query, render, store, web

    for cmd in (store.build, store.prepare, store.info, store.migrate, store.sql, store.maps_cmd,
                query.query, query.costs, model.train_cost, demo.demo, render.render,
                bus.serve, bus.agent, bus.router, bus.update, mission.mission, bench.bench,
                web.web):
        main.add_command(cmd)


_attach()
