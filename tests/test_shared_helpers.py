"""Shared helpers of hophy_store.grid against independent references: the direction tables
and the step -> direction lookup."""

from __future__ import annotations

import numpy as np
import pytest

from hophy_store.grid import DIR_DC, DIR_DR, DIR_OF_STEP, DIRS, step_dirs


# -- directions -----------------------------------------------------------------------------------

def test_direction_tables_agree_with_dirs():
    assert DIR_DR.tolist() == [d[0] for d in DIRS.tolist()]
    assert DIR_DC.tolist() == [d[1] for d in DIRS.tolist()]
    assert DIR_DR.flags.c_contiguous and DIR_DC.flags.c_contiguous
    # N, NE, E, SE, S, SW, W, NW by compass: north is row - 1, east is col + 1
    names = {(-1, 0): 0, (-1, 1): 1, (0, 1): 2, (1, 1): 3, (1, 0): 4, (1, -1): 5, (0, -1): 6,
             (-1, -1): 7}
    steps = np.array(list(names) + [(0, 0)])
    assert step_dirs(steps).tolist() == list(names.values()) + [-1]
    assert DIR_OF_STEP.tolist() == [names.get((dr, dc), -1) for dr in (-1, 0, 1)
                                    for dc in (-1, 0, 1)]


def test_step_dirs_of_a_path():
    cells = np.array([[5, 5], [4, 5], [4, 6], [5, 7], [5, 6]])
    assert step_dirs(np.diff(cells, axis=0)).tolist() == [0, 2, 3, 6]
