"""HOPHY's shipped data, installed as the package ``hophy_store.data``, and the one lookup of
the data folder.

The folder holds ``maps.toml`` (the named maps), ``raw/`` (their rasters; provenance and
checksums in ``SOURCES.md``) and ``cost_model/`` (the traversal-cost MLP weights and their
training report).  Every reader finds it through :func:`data_dir`: ``$HOPHY_DATA`` if set,
else this package's files through :mod:`importlib.resources` -- the repository's ``data/``
folder in a source checkout or editable install, ``site-packages/hophy_store/data`` in a wheel.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from ..errors import InputError

__all__ = ["ENV_VAR", "data_dir", "shipped_dir", "in_source_checkout", "weights_out_dir"]

#: Environment variable naming a data folder to use instead of the shipped one.
ENV_VAR = "HOPHY_DATA"


def shipped_dir() -> Path:
    """The data shipped with the installed package, as a folder on the file system."""
    root = resources.files(__name__)
    if not isinstance(root, Path):  # e.g. imported from a zip file
        raise InputError(
            f"HOPHY's shipped data ({root}) is not a folder on the file system; install the "
            f"wheel unpacked (pip does) or set {ENV_VAR} to a copy of the data folder"
        )
    return root


def data_dir() -> Path:
    """The HOPHY data folder: ``$HOPHY_DATA`` if set (and not empty), else :func:`shipped_dir`.

    Only looks the folder up; readers check that it holds what they need.
    """
    env = os.environ.get(ENV_VAR)
    return Path(env).expanduser() if env else shipped_dir()


def in_source_checkout() -> bool:
    """True when the shipped data is a source checkout's ``data/`` folder (a repository with
    ``pyproject.toml`` beside it), not a copy installed in ``site-packages``."""
    return (shipped_dir().parent / "pyproject.toml").is_file()


def weights_out_dir(out: str | os.PathLike[str] | None = None) -> Path:
    """Where training writes cost-model weights: ``out`` if given; else ``<data_dir>/cost_model``
    when the data folder is the user's (``$HOPHY_DATA``) or a source checkout's.

    An installed package's weights are never overwritten by default: with neither ``out`` nor
    ``$HOPHY_DATA`` outside a source checkout this raises InputError asking for ``--out``.
    """
    if out is not None:
        return Path(out).expanduser()
    if os.environ.get(ENV_VAR) or in_source_checkout():
        return data_dir() / "cost_model"
    raise InputError(
        f"no output folder given, and the shipped weights folder {shipped_dir() / 'cost_model'} "
        "belongs to the installed hophy package; name a folder for the new weights with "
        f"--out DIR (or out_dir=...), or set {ENV_VAR} to a data folder of your own"
    )
