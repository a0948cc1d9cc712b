"""The quickstart's report (``vla0.experiments.quickstart``): one table per task (success, mean
steps, the share of model outputs repaired) with the validation metrics of the held-out demo
frames, and a PNG of the training loss beside the success rates. ``cfg`` is the run's
``QuickstartConfig``; ``summaries`` maps each policy played to its evaluation's summary.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def validation_metrics(run_dir: Path) -> dict:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in rows if "val/l1" in r]
    return val[-1] if val else {}


def tables(cfg, summaries: dict[str, dict], val: dict, out: Path) -> str:
    from vla0.sim import metaworld as mw

    lines = []
    for task in cfg.tasks:
        lines += [
            f"\n### {task} (held-out seeds from {mw.EVAL_SEED_START})\n",
            "| policy | success | mean steps | repaired outputs |",
            "|---|---|---|---|",
        ]
        for name, s in summaries.items():
            t = s["suites"]["metaworld"]["tasks"][task]
            repaired = "-"
            if name in ("trained", "untrained"):
                eps = [json.loads(x) for x in (out / "eval" / name / "episodes.jsonl").read_text().splitlines()]
                calls = sum(e["extra"].get("calls", 0) for e in eps if e["task"] == task)
                rep = sum(e["extra"].get("repaired_calls", 0) for e in eps if e["task"] == task)
                repaired = f"{100 * rep / max(1, calls):.1f}% of {calls}"
            lines.append(
                f"| {name} | {t['successes']}/{t['episodes']} ({100 * t['success_rate']:.0f}%) | "
                f"{t['mean_steps']:.0f} | {repaired} |"
            )
        if "untrained" not in summaries:
            lines.append("| untrained | not played (--untrained-episodes 0) | - | - |")
    if val:
        lines.append(
            f"\nHeld-out demo frames ({val['val/samples']}): action L1 {val['val/l1']:.4f} "
            f"({val['val/l1_bins']:.2f} bins), repaired outputs {100 * val['val/repair_rate']:.1f}%, "
            f"failed {100 * val['val/failure_rate']:.1f}%."
        )
    return "\n".join(lines) + "\n"


def plot(cfg, summaries: dict[str, dict], run_dir: Path, path: Path) -> None:
    rates = {
        name: [100 * summary["suites"]["metaworld"]["tasks"][t]["success_rate"] for t in cfg.tasks]
        for name, summary in summaries.items()
    }
    untrained = f", untrained {min(cfg.episodes, cfg.untrained_episodes)}" if "untrained" in summaries else ""
    loss_and_success_plot(run_dir, list(cfg.tasks), rates, f"held-out seeds ({cfg.episodes} per task{untrained})", path,
                          fontsize=8)  # fmt: skip


def loss_and_success_plot(run_dir: Path, tasks: list[str], rates: dict[str, list[float]], title: str, path: Path,
                          fontsize: int | None = None) -> None:  # fmt: skip
    """Both quickstarts' figure: the training loss of ``run_dir`` (its metrics.jsonl) beside the
    success rate (%) of each policy in ``rates`` on each of ``tasks``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = sorted({r["step"]: r["loss"] for r in rows if "loss" in r}.items())
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot([s for s, _ in losses], [v for _, v in losses])
    ax1.set(xlabel="step", ylabel="training loss", yscale="log", title="VLA-0 training loss")
    width = 0.8 / len(rates)
    for i, (name, values) in enumerate(rates.items()):
        ax2.bar(np.arange(len(tasks)) + i * width, values, width, label=name)
    ax2.set_xticks(np.arange(len(tasks)) + width * (len(rates) - 1) / 2, tasks, fontsize=fontsize)
    ax2.set(ylabel="success %", ylim=(0, 125), title=title)
    ax2.legend(fontsize=8, ncol=len(rates), loc="upper center")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
