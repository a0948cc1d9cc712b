"""What decoding one row cost (``DecodeStats``) and the names of its counters (``DECODE_COUNTERS``).

The decode loop (``vla0.model.decode``) fills one ``DecodeStats`` per row. This module imports no
torch, so the policy's results (``vla0.policy.stream.ChunkResult``), the simulators' episode
counters (``vla0.sim.counters``) and the benchmarks take the counter names from here.
"""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass
class DecodeStats:
    """What one row cost: generated tokens (end of turn included), forwards it took part in
    (the prefill included; greedy takes one per generated token), draft tokens accepted."""

    model_calls: int = 0
    generated_tokens: int = 0
    forward_passes: int = 0
    accepted_draft_tokens: int = 0


# every field is a count that adds up over rows: what Policy keeps, an episode record logs, a benchmark sums
DECODE_COUNTERS = tuple(f.name for f in fields(DecodeStats))
