"""The policy's decode counters: their names, an episode's deltas, and the rates over results.

A model policy (``vla0.policy.local.Policy``) keeps ``POLICY_COUNTERS``; each episode logs how much
they grew during it, and the run's summary line says how many model outputs were repaired or
failed to decode (with a warning past ``WARN_FAILED``). Scripted policies keep none.
"""

from __future__ import annotations

from collections.abc import Sequence

from vla0.sim.results import EpisodeResult

# kept by vla0.policy.local.Policy: chunks and their repairs, then the decode statistics (vla0.model.decode.DecodeStats)
POLICY_COUNTERS = ("calls", "repaired_calls", "failed_calls",
                   "model_calls", "generated_tokens", "forward_passes", "accepted_draft_tokens")  # fmt: skip
WARN_FAILED = 0.10  # more failed decodes than this and the summary warns


def counters(policy) -> dict[str, int]:
    return {k: int(getattr(policy, k)) for k in POLICY_COUNTERS if hasattr(policy, k)}


def decode_rates(results: Sequence[EpisodeResult]) -> dict | None:
    """Model calls and how many outputs were repaired / failed to decode, over ``results``;
    None when the policy keeps no counters (scripted policies)."""
    logged = [r.extra for r in results if "calls" in r.extra]
    calls = sum(e["calls"] for e in logged)
    if not calls:
        return None
    repaired = sum(e.get("repaired_calls", 0) for e in logged)
    failed = sum(e.get("failed_calls", 0) for e in logged)
    return {"calls": calls, "repaired_calls": repaired, "failed_calls": failed,
            "repair_rate": repaired / calls, "failure_rate": failed / calls}  # fmt: skip


def rates_line(rates: dict) -> str:
    line = (f"model outputs: {rates['calls']} calls, {100 * rates['repair_rate']:.1f}% repaired, "
            f"{100 * rates['failure_rate']:.1f}% failed to decode")  # fmt: skip
    if rates["failure_rate"] > WARN_FAILED:
        line += (f"\nwarning: {rates['failed_calls']} of {rates['calls']} model outputs failed to decode into "
                 "actions: the checkpoint is not writing action text (untrained, or another prompt/codec?)")
    return line
