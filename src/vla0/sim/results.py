"""The runner contract shared by every simulator.

A runner is ``run(policy, tasks, episodes, seeds, out_dir=...) -> Results``. It knows the
simulator, not the method: ``policy`` is anything with ``reset()`` and ``act(obs) -> [D]``
(see ``vla0.policy``). Every finished episode is appended at once, as one JSON line, to
``episodes.jsonl`` in the output folder, so that a killed run started again skips what is
done (``EpisodeLog.done``) and shards can be merged by concatenating their logs.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

EPISODES_FILE = "episodes.jsonl"
RESULTS_FILE = "results.json"
TABLE_FILE = "results.md"


@dataclass
class EpisodeResult:
    suite: str  # benchmark or suite name ("metaworld", "libero_spatial", ...)
    task: str
    episode: int  # index of the episode within its task
    seed: int
    success: bool
    steps: int
    extra: dict = field(default_factory=dict)  # anything runner-specific (video path, repairs, ...)

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.suite, self.task, self.episode)


class EpisodeLog:
    """Append-only, crash-safe record of finished episodes (one JSON object per line)."""

    def __init__(self, out_dir: str | Path):
        self.path = Path(out_dir) / EPISODES_FILE
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def read(self) -> list[EpisodeResult]:
        if not self.path.exists():
            return []
        results = {}
        for line in self.path.read_text().splitlines():
            try:
                r = EpisodeResult(**json.loads(line))
            except (json.JSONDecodeError, TypeError):
                continue  # a line cut short by a crash: that episode is simply run again
            results[r.key] = r  # a duplicate (re-run) replaces, never double-counts
        return list(results.values())

    def done(self) -> set[tuple[str, str, int]]:
        return {r.key for r in self.read()}

    def append(self, result: EpisodeResult) -> None:
        with open(self.path, "a+b") as f:
            f.seek(0, os.SEEK_END)
            if f.tell():  # a line cut short by a crash must not swallow this record
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    f.write(b"\n")
            f.write((json.dumps(asdict(result)) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())


def summarize(results: list[EpisodeResult]) -> dict:
    """Per task, per suite and overall success rate (suite average = mean over its tasks)."""
    by_suite: dict[str, dict[str, list[EpisodeResult]]] = {}
    for r in results:
        by_suite.setdefault(r.suite, {}).setdefault(r.task, []).append(r)
    suites = {}
    for suite, tasks in sorted(by_suite.items()):
        task_rows = {}
        for task, rs in sorted(tasks.items()):
            task_rows[task] = {
                "episodes": len(rs),
                "successes": sum(r.success for r in rs),
                "success_rate": sum(r.success for r in rs) / len(rs),
                "mean_steps": sum(r.steps for r in rs) / len(rs),
            }
        n = sum(t["episodes"] for t in task_rows.values())
        s = sum(t["successes"] for t in task_rows.values())
        suites[suite] = {"episodes": n, "successes": s, "success_rate": s / n, "tasks": task_rows}
    overall = sum(v["success_rate"] for v in suites.values()) / len(suites) if suites else 0.0
    return {"suites": suites, "mean_success_rate": overall, "episodes": len(results)}


def write_results(out_dir: str | Path, results: list[EpisodeResult], meta: dict | None = None) -> dict:
    """Write results.json (summary + every episode) and results.md; return the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    payload = {"meta": meta or {}, "summary": summary, "episodes": [asdict(r) for r in results]}
    tmp = out / (RESULTS_FILE + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(out / RESULTS_FILE)
    (out / TABLE_FILE).write_text(markdown_table(summary))
    return summary


def markdown_table(summary: dict) -> str:
    lines = ["| suite | task | episodes | success % | mean steps |", "|---|---|---|---|---|"]
    for suite, s in summary["suites"].items():
        for task, t in s["tasks"].items():
            lines.append(
                f"| {suite} | {task} | {t['episodes']} | {100 * t['success_rate']:.1f} | {t['mean_steps']:.1f} |"
            )
        lines.append(f"| {suite} | **all** | {s['episodes']} | **{100 * s['success_rate']:.1f}** | |")
    lines.append(f"\nMean success over suites: **{100 * summary['mean_success_rate']:.1f}%**\n")
    return "\n".join(lines)
