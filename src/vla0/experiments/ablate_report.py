"""The ablation table from the evaluation folders: per-seed counts, the markdown table in the
paper's layout, the JSON record, the headroom verdict against the baselines, and the plot."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vla0.errors import UserError
from vla0.experiments.ablate_jobs import evaluated
from vla0.experiments.ablate_stats import interval, seed_rates
from vla0.experiments.ablate_variants import PAPER_FULL, Variant


def _eval_rows(eval_dir: Path) -> dict:
    summary = json.loads((eval_dir / "results.json").read_text())["summary"]
    return {(suite, task): t for suite, s in summary["suites"].items() for task, t in s["tasks"].items()}


def _counts(per_seed: list[dict]) -> dict:
    keys = sorted(per_seed[0])
    return {"keys": keys, "counts": np.array([[[r[k]["successes"], r[k]["episodes"]] for k in keys] for r in per_seed])}


def collect(
    variants: list[Variant],
    seeds: list[int],
    out: Path,
    baselines: tuple[Variant, ...] = (),
    finished_only: bool = False,
    episodes: int | None = None,
) -> dict:
    """Per variant (and baseline, evaluated once): ``counts [S, T, 2]`` from the evaluation folders,
    the tasks, and the seeds counted. ``finished_only``: the seeds whose evaluation has finished
    (``episodes`` of them, or written results when unknown); variants with none are left out."""

    def done(d: Path) -> bool:
        return evaluated(d, episodes) if episodes is not None else (d / "results.json").is_file()

    table = {}
    for v in variants:
        counted = [s for s in seeds if not finished_only or done(out / "evals" / f"{v.name}-seed{s}")]
        if counted:
            table[v.name] = {
                **_counts([_eval_rows(out / "evals" / f"{v.name}-seed{s}") for s in counted]),
                "seeds": counted,
            }
    for b in baselines:
        if not finished_only or done(out / "evals" / b.name):
            table[b.name] = {**_counts([_eval_rows(out / "evals" / b.name)]), "seeds": []}
    return table


def report(
    variants: list[Variant],
    seeds: list[int],
    table: dict,
    title: str,
    command: str,
    group_by_suite: bool = False,
    baselines: tuple[Variant, ...] = (),
) -> tuple[str, dict]:
    """The markdown table (the paper's layout) and the JSON record; baselines (evaluated once,
    no training) are rows below the variants, and decide whether the benchmark can show anything.
    A table that lacks some variant x seed (``collect(finished_only=True)``) is marked partial,
    and each row names the training seeds it counts."""
    if not any(v.name in table for v in variants):
        raise UserError("no variant has a finished evaluation yet")
    counted = {v.name: table[v.name].get("seeds", seeds) for v in variants if v.name in table}
    missing = {v.name: [s for s in seeds if s not in counted.get(v.name, [])] for v in variants}
    missing = {name: m for name, m in missing.items() if m}
    partial = bool(missing)
    variants = [v for v in variants if v.name in table]
    baselines = tuple(b for b in baselines if b.name in table)
    first = table[variants[0].name]["keys"]
    columns = first
    header = [k[1] if not group_by_suite else f"{k[0]}/{k[1]}" for k in columns]
    n_episodes = int(table[variants[0].name]["counts"][0, 0, 1])
    over = (
        f"mean over the training seeds named in each row, of {len(seeds)}: PARTIAL, only the evaluations that "
        "have finished; vs full: against full on the same seeds"
        if partial
        else f"mean over {len(seeds)} training seed(s): {', '.join(map(str, seeds))}"
    )
    lines = [
        f"# {title}",
        "",
        f"`{command}`",
        "",
        f"Success % per task ({over}; {n_episodes} episodes per task and seed), the mean over tasks with "
        "its 95% interval over training seeds and episodes (hierarchical bootstrap), and the paper's LIBERO "
        "average (Table 2) for reference.",
        "",
        "| variant | differs from full by (flags) | " + " | ".join(header) + " | mean [95% interval] | "
        "vs full | paper (LIBERO avg) | paper vs full |",
        "|---|---|" + "---|" * len(header) + "---|---|---|---|",
    ]
    record = {"title": title, "command": command, "seeds": seeds, "partial": partial, "variants": {}}
    full_mean = None
    for v, baseline in [(v, False) for v in variants] + [(b, True) for b in baselines]:
        counts = table[v.name]["counts"]
        if table[v.name]["keys"] != first:
            raise UserError(f"{v.name} was evaluated on other tasks than {variants[0].name}")
        mean, lo, hi = interval(counts)
        per_task = seed_rates(counts).mean(axis=0)
        if v.name == "full":
            full_mean = mean
        # against full on the same training seeds (a finished table: all of them; a baseline: full's mean)
        ref = None if full_mean is None or v.name == "full" else full_mean if baseline else _full_on(table, v.name)
        delta = "" if ref is None else f"{100 * (mean - ref):+.1f}"
        cells = " | ".join(f"{100 * r:.1f}" for r in per_task)
        entry = {
            "what": v.what,
            "mean": mean,
            "interval95": [lo, hi],
            "tasks": {"/".join(k): float(r) for k, r in zip(first, per_task)},
            "counts": {"/".join(k): counts[:, i].tolist() for i, k in enumerate(first)},
        }
        if baseline:
            lines.append(
                f"| *{v.name}* (baseline) | {v.what} | {cells} | {100 * mean:.1f} [{100 * lo:.1f}, "
                f"{100 * hi:.1f}] | {delta} | | |"
            )
            record.setdefault("baselines", {})[v.name] = entry
            continue
        paper_delta = "" if v.paper is None or v.name == "full" else f"{v.paper - PAPER_FULL:+.1f}"
        entry["seeds"] = counted[v.name]
        name = v.name if not partial else f"{v.name} ({_seed_list(counted[v.name])})"
        lines.append(
            f"| {name} | {v.flags} | {cells} | **{100 * mean:.1f}** [{100 * lo:.1f}, {100 * hi:.1f}] | "
            f"{delta} | {v.paper if v.paper is not None else ''} | {paper_delta} |"
        )
        record["variants"][v.name] = {
            "train_flags": list(v.train),
            "eval_flags": list(v.eval),
            "paper": v.paper,
            **entry,
        }
    lines += ["", "Rows differ from `full` in exactly one setting; `no-ensemble` evaluates the `full` models."]
    if partial:
        lines += ["", "Not finished yet: " + "; ".join(f"{name} ({_seed_list(m)})" for name, m in missing.items()) + "."]
        record["missing"] = missing
    if full_mean is not None and baselines:
        verdict = headroom(record)
        record["headroom"] = verdict
        lines += ["", verdict]
    return "\n".join(lines) + "\n", record


def _seed_list(seeds: list[int]) -> str:
    return f"seed{'s' * (len(seeds) > 1)} {', '.join(map(str, seeds))}"


def _full_on(table: dict, name: str) -> float | None:
    """full's mean over the training seeds that ``name`` counts; None if full lacks one of them."""
    full_seeds = table["full"].get("seeds")
    seeds = table[name].get("seeds", full_seeds)
    if full_seeds is None or seeds == full_seeds:
        return float(seed_rates(table["full"]["counts"]).mean())
    if not set(seeds) <= set(full_seeds):
        return None
    return float(seed_rates(table["full"]["counts"])[[full_seeds.index(s) for s in seeds]].mean())


def headroom(record: dict) -> str:
    """Whether ``full`` leaves room for an ablation to show anything: its interval clear of the
    baselines' and of 100%."""
    full = record["variants"]["full"]
    lo, hi = full["interval95"]
    parts = []
    for name, b in record.get("baselines", {}).items():
        clear = lo > b["interval95"][1]
        parts.append(
            f"{'clearly above' if clear else 'NOT clearly above'} {name} ({100 * b['mean']:.1f}%, "
            f"intervals {'apart' if clear else 'overlap'})"
        )
    top = hi < 1.0
    parts.append("below 100%" if top else "NOT below 100% (its interval reaches 100%)")
    ok = top and all(lo > b["interval95"][1] for b in record.get("baselines", {}).values())
    return (f"Headroom: full ({100 * full['mean']:.1f}%) is " + ", ".join(parts) + ": "
            + ("an ablation can show a difference here." if ok else "this benchmark cannot rank the variants well."))


def plot(record: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(record["variants"])
    means = [100 * record["variants"][n]["mean"] for n in names]
    lo = [m - 100 * record["variants"][n]["interval95"][0] for n, m in zip(names, means)]
    hi = [100 * record["variants"][n]["interval95"][1] - m for n, m in zip(names, means)]
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 4))
    ax.bar(names, means, yerr=[lo, hi], capsize=4, color="tab:blue", label="this run (95% interval)")
    paper = [record["variants"][n]["paper"] for n in names]
    ax.scatter(names, paper, color="tab:red", marker="_", s=400, zorder=3, label="paper, LIBERO avg")
    ax.set(ylabel="success %", ylim=(0, 105), title=record["title"])
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(
    out: Path,
    variants: list[Variant],
    seeds: list[int],
    title: str,
    command: str,
    group_by_suite: bool = False,
    baselines: tuple[Variant, ...] = (),
    finished_only: bool = False,
    episodes: int | None = None,
) -> str:
    table = collect(variants, seeds, out, baselines, finished_only, episodes)
    text, record = report(variants, seeds, table, title, command, group_by_suite, baselines)
    (out / "ablations.md").write_text(text)
    (out / "ablations.json").write_text(json.dumps(record, indent=2))
    plot(record, out / "ablations.png")
    return text
