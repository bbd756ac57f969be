"""The friction layer is written when read, not at each change (:mod:`planner.friction`):
after changes noted node by node, a write leaves every cell with its node's current factor.
How a planner with a cost bank defers it is tested in ``tests/test_costbank.py``."""

from __future__ import annotations

import numpy as np

from planner.friction import FrictionLayer


def test_the_layer_equals_every_cells_node_factor_after_deferred_changes() -> None:
    rng = np.random.default_rng(7)
    h, w, n = 40, 50, 30
    node = rng.integers(-1, n, size=(h, w)).astype(np.int32)
    bbox = np.zeros((n, 4), dtype=np.int32)
    for k in range(n):
        rr, cc = np.nonzero(node == k)
        bbox[k] = (rr.min(), cc.min(), rr.max() + 1, cc.max() + 1) if rr.size else (0, 0, 0, 0)
    factors = np.ones(n)
    layer = np.ones((h, w), dtype=np.float32)
    fl = FrictionLayer(layer, node, bbox)
    for _ in range(3):  # two changes noted before one write
        changed = rng.choice(n, size=5, replace=False)
        factors = factors.copy()
        factors[changed] = rng.uniform(0.5, 1.0, size=5)
        fl.defer(changed, factors)
    assert fl.pending > 0 and fl.syncs == 0
    fl.sync()
    want = np.where(node >= 0, factors.astype(np.float32)[np.maximum(node, 0)], 1.0)
    assert np.array_equal(layer, want.astype(np.float32))
    assert fl.pending == 0
    fl.sync()  # nothing due: nothing written
    assert fl.syncs == 1
