"""``hophy train-cost``: train the traversal-cost MLP (needs torch)."""

from __future__ import annotations

import click

from .common import emit


@click.command("train-cost")
@click.option("--seed", default=0, show_default=True, help="Training seed.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False),
              help="Output folder (default: data/cost_model, the shipped weights).")
@click.option("--agent", "agent_names", multiple=True, help="Agent(s) to train (default: all).")
@click.option("--json", "as_json", is_flag=True, help="Print the training report as JSON.")
def train_cost(seed: int, out_dir: str | None, agent_names: tuple[str, ...], as_json: bool) -> None:
    """Train the traversal-cost MLP (torch, CPU) from the documented vehicle model."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise click.ClickException("training needs torch: pip install 'hophy[train]' "
                                   "(torch==2.13.0, the CPU build)") from None
    from agents.train import train_cost_model
    from agents.vehicles import get_agent

    agents = [get_agent(n) for n in agent_names] or None
    report = train_cost_model(seed=seed, out_dir=out_dir, agents=agents)
    emit(report, as_json, lambda o: "\n".join(
        f"{name}: {m['n_samples']} samples, {m['epochs']} epochs in {m['train_seconds']:.1f} s, "
        f"held-out MSE {m['final_holdout_mse']:.3g}" for name, m in o["models"].items()))


