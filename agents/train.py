"""Train the traversal-cost MLP on the teacher's samples (torch, CPU, seeded, deterministic).

Architecture (the paper's): 5 normalised inputs -> tanh(10) -> tanh(48) -> 3 linear heads.
The heads predict, standardised, ``log`` of cost per 100 m, ``log`` of risk per 100 m and
``log`` of achieved/target speed; the inference side exponentiates and multiplies by the
distance, so every head output is positive by construction.

One model per agent (the paper trains one per platform): ``data/cost_model/<agent>.npz`` plus
``data/cost_model/report.json``.  torch is imported here only; queries never need it.
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from hophy_store.agentspec import AgentSpec
from hophy_store.errors import InputError

from . import teacher
from .vehicles import load_catalog, physics_signature

__all__ = ["HIDDEN", "EPOCHS", "train_agent_model", "train_cost_model", "torch_directed_costs"]

HIDDEN: tuple[int, int] = (10, 48)
EPOCHS = 1000
BATCH = 512
LR = 2e-2
#: Fraction of the 18,090 samples held out for the validation loss.
HOLDOUT = 0.1
#: Size of the clean (noise-free) teacher test set for the error report.
N_TEST = 5000


def _normalise(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return (2.0 * (np.clip(x, lo, hi) - lo) / (hi - lo) - 1.0).astype(np.float32)


#: Index of the friction feature (the network is monotone in it by construction).
FRICTION = teacher.FEATURES.index("friction")
#: (layer-1, layer-2) units that see friction; the rest never do and are unconstrained.
N_FRICTION_UNITS: tuple[int, int] = (4, 24)


def _build_net(torch):  # type: ignore[no-untyped-def]
    """The 5 -> 10 -> 48 -> 3 tanh MLP, sign-constrained so that every output is monotone in
    friction: the first ``N_FRICTION_UNITS`` layer-1 units have friction weights <= 0 (they
    fall as friction rises), the others have none; layer-2 unit j has a fixed sign s_j
    (alternating +1/-1) and weights s_j * softplus(.) from the friction units (free from the
    others), so it falls (s_j = +1) or rises (s_j = -1) with friction; the cost and risk
    heads weigh unit j by s_j * softplus(.), the speed head by -s_j * softplus(.).  So cost and
    risk never fall and speed never rises when friction falls (rain), whatever the training."""
    nn = torch.nn
    F = torch.nn.functional
    n_in, (n1, n2) = len(teacher.FEATURES), HIDDEN

    class MonotoneMLP(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.l1 = nn.Linear(n_in, n1)
            self.l2 = nn.Linear(n1, n2)
            self.l3 = nn.Linear(n2, 3)
            sign = torch.ones(n2)
            sign[1::2] = -1.0
            self.register_buffer("sign", sign)
            self.register_buffer("head", torch.tensor([1.0, 1.0, -1.0]))
            fa, fc = N_FRICTION_UNITS
            m1 = torch.zeros(n1, n_in)  # friction weights of the friction units A (<= 0)
            m1[:fa, FRICTION] = 1.0
            f1 = torch.ones(n1, n_in)  # free weights: no unit outside A sees friction
            f1[:, FRICTION] = 0.0
            m2 = torch.zeros(n2, n1)  # C <- A: sign-constrained
            m2[:fc, :fa] = 1.0
            f2 = torch.ones(n2, n1)  # D <- A: zero; * <- B: free
            f2[:, :fa] = 0.0
            m3 = torch.zeros(3, n2)  # heads <- C: sign-constrained; <- D: free
            m3[:, :fc] = 1.0
            for name, t in (("m1", m1), ("f1", f1), ("m2", m2), ("f2", f2), ("m3", m3)):
                self.register_buffer(name, t)

        def effective(self):  # type: ignore[no-untyped-def]
            sp = F.softplus
            w1 = self.l1.weight * self.f1 - sp(self.l1.weight) * self.m1
            w2 = self.l2.weight * self.f2 + self.sign[:, None] * sp(self.l2.weight) * self.m2
            w3c = self.head[:, None] * self.sign[None, :] * sp(self.l3.weight)
            w3 = self.l3.weight * (1 - self.m3) + w3c * self.m3
            return w1, self.l1.bias, w2, self.l2.bias, w3, self.l3.bias

        def forward(self, x):  # type: ignore[no-untyped-def]
            w1, b1, w2, b2, w3, b3 = self.effective()
            h = torch.tanh(F.linear(x, w1, b1))
            h = torch.tanh(F.linear(h, w2, b2))
            return F.linear(h, w3, b3)

    return MonotoneMLP()


def _rel_err_summary(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    rel = np.abs(pred - ref) / np.maximum(np.abs(ref), 1e-12)
    return {
        "median": float(np.median(rel)),
        "p95": float(np.percentile(rel, 95)),
        "p99": float(np.percentile(rel, 99)),
        "max": float(rel.max()),
    }


def _predict_terms(weights: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """numpy float64 forward pass: per-move (cost, risk, speed_mps) for raw features ``x``."""
    z = _normalise(x, weights["x_lo"], weights["x_hi"]).astype(np.float64)
    h = np.tanh(z @ weights["w1"].T.astype(np.float64) + weights["b1"])
    h = np.tanh(h @ weights["w2"].T.astype(np.float64) + weights["b2"])
    y = h @ weights["w3"].T.astype(np.float64) + weights["b3"]
    y = np.exp(y * weights["y_std"] + weights["y_mean"])
    per = x[:, 4] / teacher.L0_M
    return np.stack([y[:, 0] * per, y[:, 1] * per, np.minimum(y[:, 2], 1.0) * x[:, 3]], axis=1)


def train_agent_model(agent: AgentSpec, seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Train one agent's MLP; returns ``(weights, report)``.  Deterministic for a given seed."""
    import torch

    x, y = teacher.training_set(agent, seed=seed)
    lo, hi = teacher.feature_box(agent).as_arrays()
    ylog = np.log(y)
    y_mean, y_std = ylog.mean(axis=0), ylog.std(axis=0)
    xn = _normalise(x, lo, hi)
    yn = ((ylog - y_mean) / y_std).astype(np.float32)

    n = len(xn)
    perm = np.random.default_rng(seed + 1).permutation(n)
    n_val = int(round(HOLDOUT * n))
    val, tr = perm[:n_val], perm[n_val:]

    torch.manual_seed(seed)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # bitwise-reproducible reductions
    torch.use_deterministic_algorithms(True)
    try:
        net = _build_net(torch)
        xt, yt = torch.from_numpy(xn[tr]), torch.from_numpy(yn[tr])
        xv, yv = torch.from_numpy(xn[val]), torch.from_numpy(yn[val])
        opt = torch.optim.Adam(net.parameters(), lr=LR)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=EPOCHS, eta_min=LR * 0.01)
        gen = torch.Generator().manual_seed(seed)
        curve: list[tuple[int, float, float]] = []
        t0 = time.perf_counter()
        for epoch in range(EPOCHS):
            net.train()
            order = torch.randperm(len(xt), generator=gen)
            total = 0.0
            for i in range(0, len(xt), BATCH):
                idx = order[i : i + BATCH]
                opt.zero_grad()
                loss = torch.mean((net(xt[idx]) - yt[idx]) ** 2)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            sched.step()
            if epoch % 50 == 0 or epoch == EPOCHS - 1:
                with torch.no_grad():
                    v = float(torch.mean((net(xv) - yv) ** 2))
                curve.append((epoch, total / len(xt), v))
        train_s = time.perf_counter() - t0
    finally:
        torch.set_num_threads(prev_threads)
        torch.use_deterministic_algorithms(False)

    weights: dict[str, np.ndarray] = {}
    with torch.no_grad():
        for i, arr in enumerate(net.effective()):
            weights[("w", "b")[i % 2] + str(i // 2 + 1)] = arr.detach().numpy().astype(np.float32).copy()
    weights.update(
        x_lo=lo, x_hi=hi, y_mean=y_mean.astype(np.float64), y_std=y_std.astype(np.float64),
    )

    # Held-out error against the clean teacher, on fresh samples at the agent's own speed.
    rng = np.random.default_rng(seed + 1000)
    xs = teacher.sample_inputs(agent, N_TEST, rng)
    xs[:, 3] = agent.target_speed_mps
    ref = teacher.evaluate(agent, xs[:, 0], xs[:, 1], xs[:, 2], xs[:, 3], xs[:, 4])
    pred = _predict_terms(weights, xs)
    w_ref = 8 * ref.cost + 4 * ref.risk + 0.02 * ref.time_s + 1.0
    w_pred = 8 * pred[:, 0] + 4 * pred[:, 1] + 0.02 * xs[:, 4] / pred[:, 2] * np.sqrt(1 + (xs[:, 0] / 100) ** 2) + 1.0
    report = {
        "agent": agent.name,
        "spec": agent.to_row(),
        "physics": physics_signature(agent),
        "n_samples": int(n),
        "n_train": int(len(tr)),
        "n_holdout": int(n_val),
        "epochs": EPOCHS,
        "batch": BATCH,
        "lr": LR,
        "train_seconds": round(train_s, 2),
        "loss_curve": [{"epoch": e, "train_mse": round(a, 6), "holdout_mse": round(b, 6)} for e, a, b in curve],
        "final_holdout_mse": curve[-1][2],
        "error_vs_teacher": {
            "n_test": N_TEST,
            "cost": _rel_err_summary(pred[:, 0], ref.cost),
            "risk": _rel_err_summary(pred[:, 1], ref.risk),
            "speed": _rel_err_summary(pred[:, 2], ref.speed_mps),
            "objective_w": _rel_err_summary(w_pred, w_ref),
        },
    }
    return weights, report


def train_cost_model(
    seed: int = 0,
    out_dir: str | Path | None = None,
    agents: Iterable[AgentSpec] | None = None,
) -> dict[str, object]:
    """Train one MLP per agent (default: the shipped catalog) and write ``<agent>.npz`` files
    and ``report.json`` to ``out_dir`` (default: the data directory's ``cost_model/``)."""
    import torch

    from .costmodel import weights_dir

    out = Path(out_dir) if out_dir is not None else weights_dir()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output directory {out}: {exc.strerror or exc}") from None
    specs = list(agents) if agents is not None else list(load_catalog().values())
    if not specs:
        raise InputError("train_cost_model needs at least one agent")
    models = {}
    for agent in specs:
        weights, rep = train_agent_model(agent, seed=seed)
        meta = json.dumps({"agent": agent.name, "spec": agent.to_row(), "physics": physics_signature(agent),
                           "seed": seed, "features": list(teacher.FEATURES)})
        np.savez(out / f"{agent.name}.npz", meta=np.array(meta), **weights)
        models[agent.name] = rep
    report = {
        "seed": seed,
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "architecture": {"inputs": list(teacher.FEATURES), "hidden": list(HIDDEN), "activation": "tanh",
                         "heads": ["log cost per 100 m", "log risk per 100 m", "log speed ratio"]},
        "objective": {"cost": 8.0, "risk": 4.0, "time_s": 0.02, "step": 1.0},
        "models": models,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    return report


def torch_directed_costs(
    inputs,  # planner.costs.CellInputs
    agent: AgentSpec,
    weights: dict[str, np.ndarray],
    window: tuple[int, int, int, int] | None = None,
    dtype: str = "float64",
    chunk: int = 1 << 20,
) -> np.ndarray:
    """Reference costs ``(8, h, w)`` float32: features and rules in numpy, the MLP in torch.

    Independent of the compiled kernels (used by tests and the benchmark's torch path)."""
    import torch

    from hophy_store.grid import DIRS

    from .costmodel import OBJECTIVE_WEIGHTS
    from .vehicles import base_friction_table

    H, W = inputs.grid.shape
    r0, c0, r1, c1 = (0, 0, H, W) if window is None else window
    h, w = r1 - r0, c1 - c0
    pad = lambda a, fill: np.pad(np.asarray(a), 1, constant_values=fill)  # noqa: E731
    elev = pad(inputs.elevation_m.astype(np.float64), 0.0)
    lc = pad(inputs.landcover, 0).astype(np.intp)
    rough = pad(inputs.roughness.astype(np.float64), 0.0)
    valid = pad(inputs.valid, False)
    fric = pad(inputs.friction.astype(np.float64), 0.0)
    blocked = pad(inputs.blocked, True)
    mu_cell = base_friction_table()[lc] * fric
    allowed = np.zeros(9, dtype=bool)
    allowed[list(agent.allowed_codes)] = True
    src = (slice(r0 + 1, r1 + 1), slice(c0 + 1, c1 + 1))
    tdt = getattr(torch, dtype)
    layers = [(torch.from_numpy(weights[f"w{i}"]).to(tdt), torch.from_numpy(weights[f"b{i}"]).to(tdt)) for i in (1, 2, 3)]
    lo, hi = weights["x_lo"], weights["x_hi"]
    wc, wr, wt, ws = OBJECTIVE_WEIGHTS
    out = np.full((8, h, w), np.inf, dtype=np.float32)
    for k, (dr, dc) in enumerate(DIRS):
        dst = (slice(r0 + 1 + dr, r1 + 1 + dr), slice(c0 + 1 + dc, c1 + 1 + dc))
        dist = inputs.grid.cell_size_m * float(np.hypot(dr, dc))
        with np.errstate(invalid="ignore"):
            tan = (elev[dst] - elev[src]) / dist
        r_m = 0.5 * (rough[src] + rough[dst])
        mu = 0.5 * (mu_cell[src] + mu_cell[dst])
        ok = valid[src] & valid[dst] & ~blocked[dst] & allowed[lc[dst]]
        ok &= np.abs(100.0 * tan) <= agent.max_grade_pct
        ok &= teacher.traction_ratio(100.0 * tan, r_m, mu, agent) <= 1.0
        x = np.stack([100.0 * tan[ok], r_m[ok], mu[ok],
                      np.full(ok.sum(), agent.target_speed_mps), np.full(ok.sum(), dist)], axis=1)
        z = torch.from_numpy(2.0 * (np.clip(x, lo, hi) - lo) / (hi - lo) - 1.0).to(tdt)
        parts = []
        with torch.no_grad():
            for i in range(0, len(z), chunk):  # bounded memory for the 48-unit layer
                a = torch.tanh(z[i : i + chunk] @ layers[0][0].T + layers[0][1])
                a = torch.tanh(a @ layers[1][0].T + layers[1][1])
                parts.append((a @ layers[2][0].T + layers[2][1]).to(torch.float64).numpy())
        y = np.concatenate(parts) if parts else np.empty((0, 3))
        y = np.exp(y * weights["y_std"] + weights["y_mean"])
        per = dist / teacher.L0_M
        t = dist * np.sqrt(1.0 + tan[ok] ** 2) / (np.minimum(y[:, 2], 1.0) * agent.target_speed_mps)
        out[k][ok] = (wc * y[:, 0] * per + wr * y[:, 1] * per + wt * t + ws).astype(np.float32)
    return out
