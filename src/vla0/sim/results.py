"""The runner contract shared by every simulator.

A runner is ``run(policy, tasks, episodes, seeds, out_dir=...) -> Results``. It knows the
simulator, not the method: ``policy`` is anything with ``reset()`` and ``act(obs) -> [D]``
(see ``vla0.policy.local``). Every finished episode is appended at once, as one JSON line, to
``episodes.jsonl`` in the output folder, so that a killed run started again skips what is
done (``EpisodeLog.done``) and shards can be merged by concatenating their logs.

The log is read strictly: only a torn last line (a kill while it was being written) is
forgiven. Any other line that does not parse or fit ``EpisodeResult`` is an error naming
the file and line, because skipping it would silently run (and overwrite) finished work.
The episode loop that writes the log is ``vla0.sim.runner``.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from vla0.errors import UserError
from vla0.storage.records import write_atomic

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
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        torn = lines.pop()  # b"" when the file ends with a newline, else a line cut short by a kill
        results = {}
        for number, line in enumerate(lines, start=1):
            r = self._parse(line, number)
            results[r.key] = r  # a duplicate (re-run) replaces, never double-counts
        if torn:
            try:
                r = EpisodeResult(**json.loads(torn))
            except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
                pass  # torn by a kill: that episode is simply run again
            else:
                results[r.key] = r  # complete, only its newline is missing
        return list(results.values())

    def _parse(self, line: bytes, number: int) -> EpisodeResult:
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise UserError(
                f"{self.path} line {number} is not JSON ({line[:60]!r}); only the last line may be "
                "torn by a kill: repair or delete that line"
            ) from None
        try:
            return EpisodeResult(**record)
        except TypeError as e:
            keys = ", ".join(record) if isinstance(record, dict) else type(record).__name__
            raise UserError(f"{self.path} line {number} is not an episode record ({e}; it has {keys})") from None

    def done(self) -> set[tuple[str, str, int]]:
        return {r.key for r in self.read()}

    def append(self, result: EpisodeResult) -> None:
        with open(self.path, "a+b") as f:
            f.seek(0, os.SEEK_END)
            if f.tell():
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    f.seek(0)
                    data = f.read()
                    start = data.rfind(b"\n") + 1
                    try:
                        EpisodeResult(**json.loads(data[start:]))
                        f.write(b"\n")  # a complete record that only lacks its newline stays
                    except (json.JSONDecodeError, UnicodeDecodeError, TypeError):
                        f.truncate(start)  # a torn line goes, so that it never becomes a middle line
                        f.seek(0, os.SEEK_END)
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
    write_atomic(out / RESULTS_FILE, json.dumps(payload, indent=2))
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
