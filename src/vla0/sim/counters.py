"""The policy's decode counters: their names, an episode's deltas, and the rates over results.

A model policy (``vla0.policy.local.Policy``) keeps the counters of ``POLICY_COUNTERS``; each
episode logs how much they grew during it, and the run's summary line says how many model
outputs were repaired or failed to decode (with a warning past ``WARN_FAILED``). Scripted
policies keep none. An episode record (like a ``vla0 serve`` reply) names the chunks predicted
``calls``: the policy's ``chunks`` attribute (``ATTRIBUTES``).
"""

from __future__ import annotations

from collections.abc import Sequence

from vla0.model.stats import DECODE_COUNTERS
from vla0.sim.results import EpisodeResult

# an episode record's counters: chunks and their repairs, then the decode statistics (vla0.model.stats.DecodeStats)
CHUNK_COUNTERS = ("calls", "repaired_calls", "failed_calls")
POLICY_COUNTERS = (*CHUNK_COUNTERS, *DECODE_COUNTERS)
ATTRIBUTES = {"calls": "chunks"}  # a record's counter -> the policy attribute it counts, where they differ
WARN_FAILED = 0.10  # more failed decodes than this and the summary warns


def counters(policy) -> dict[str, int]:
    """The policy's counters under the records' names. A policy of its own may keep ``calls`` itself."""
    out = {}
    for k in POLICY_COUNTERS:
        name = next((n for n in (ATTRIBUTES.get(k, k), k) if hasattr(policy, n)), None)
        if name is not None:
            out[k] = int(getattr(policy, name))
    return out


def chunk_counters(result) -> dict[str, int]:
    """What one row of ``predict_chunks`` (a ``vla0.policy.stream.ChunkResult``) adds to an episode's
    counters: the counts ``Policy.predict_chunks`` adds to the policy's own."""
    out = dict(zip(CHUNK_COUNTERS, (1, int(result.repaired), int(result.failed)), strict=True))
    if result.stats is not None:
        out.update({k: int(getattr(result.stats, k)) for k in DECODE_COUNTERS})
    return out


def decode_rates(results: Sequence[EpisodeResult]) -> dict | None:
    """Model calls and how many outputs were repaired / failed to decode, over ``results``;
    None when the policy keeps no counters (scripted policies)."""
    logged = [r.extra for r in results if "calls" in r.extra]
    calls = sum(e["calls"] for e in logged)
    if not calls:
        return None
    repaired = sum(e.get("repaired_calls", 0) for e in logged)
    failed = sum(e.get("failed_calls", 0) for e in logged)
    return {
        "calls": calls,
        "repaired_calls": repaired,
        "failed_calls": failed,
        "repair_rate": repaired / calls,
        "failure_rate": failed / calls,
    }


def rates_line(rates: dict) -> str:
    line = (
        f"model outputs: {rates['calls']} calls, {100 * rates['repair_rate']:.1f}% repaired, "
        f"{100 * rates['failure_rate']:.1f}% failed to decode"
    )
    if rates["failure_rate"] > WARN_FAILED:
        line += (f"\nwarning: {rates['failed_calls']} of {rates['calls']} model outputs failed to decode into "
                 "actions: the checkpoint is not writing action text (untrained, or another prompt/codec?)")
    return line
