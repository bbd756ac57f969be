"""Seeded, distance-stratified start-goal pairs for evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hophy_store.errors import InputError

#: Strata as fractions of the map diagonal (in cells): short, medium, long.
DEFAULT_STRATA: tuple[tuple[float, float], ...] = ((0.05, 0.2), (0.2, 0.45), (0.45, 0.9))


def stratified_pairs(ok: np.ndarray, n: int, seed: int = 0,
                     strata: tuple[tuple[float, float], ...] = DEFAULT_STRATA,
                     max_tries: int = 200_000) -> np.ndarray:
    """``(n, 4)`` int64 rows ``(sr, sc, gr, gc)``: starts and goals on cells where ``ok`` is
    true, ``n / len(strata)`` pairs per straight-line distance stratum."""
    if n < 1:
        raise InputError(f"need at least one pair, got {n}")
    cells = np.argwhere(ok)
    if len(cells) < 2:
        raise InputError("fewer than two usable cells: cannot draw start-goal pairs")
    h, w = ok.shape
    diag = float(np.hypot(h, w))
    rng = np.random.default_rng(seed)
    per = [n // len(strata) + (1 if i < n % len(strata) else 0) for i in range(len(strata))]
    out = []
    for (lo, hi), k in zip(strata, per):
        got = 0
        tries = 0
        while got < k:
            tries += 1
            if tries > max_tries:
                raise InputError(f"could not draw {k} pairs {lo:.2f}-{hi:.2f} x diagonal apart; "
                                 "the usable area is too small for this stratum")
            a = cells[rng.integers(len(cells))]
            b = cells[rng.integers(len(cells))]
            d = float(np.hypot(*(a - b))) / diag
            if lo <= d < hi:
                out.append([a[0], a[1], b[0], b[1]])
                got += 1
    return np.asarray(out, dtype=np.int64)


def save_pairs(path: str | Path, pairs: np.ndarray, meta: dict) -> None:
    Path(path).write_text(json.dumps({**meta, "pairs": pairs.tolist()}))


def load_pairs(path: str | Path) -> np.ndarray:
    return np.asarray(json.loads(Path(path).read_text())["pairs"], dtype=np.int64)
