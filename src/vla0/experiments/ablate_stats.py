"""The ablation table's statistics: success rates per seed and task, and the mean's interval over
training seeds and episodes (a hierarchical bootstrap)."""

from __future__ import annotations

import numpy as np


def seed_rates(counts: np.ndarray) -> np.ndarray:
    """``counts [S, T, 2]`` (successes, episodes per seed and task) -> success rates ``[S, T]``."""
    counts = np.asarray(counts, dtype=np.float64)
    return counts[..., 0] / counts[..., 1]


def interval(counts, level: float = 0.95, resamples: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Mean success (over seeds, then tasks) and its ``level`` interval, over training seeds and episodes.

    A two-level (hierarchical) percentile bootstrap: resample the training seeds with
    replacement, then each chosen seed's episodes of every task (a binomial draw at that
    seed's observed rate); the statistic is the mean over seeds and tasks. Both sources of
    noise widen it: seeds that disagree and few episodes per seed. With one seed it is the
    episode bootstrap alone. Deterministic for a given ``seed``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.ndim == 2:  # [S, 2]: one task
        counts = counts[:, None, :]
    if counts.ndim != 3 or counts.shape[-1] != 2 or counts.shape[0] < 1 or (counts[..., 1] < 1).any():
        raise ValueError(f"counts must be [seeds, tasks, (successes, episodes)] with episodes >= 1, got {counts.shape}")
    if (counts[..., 0] < 0).any() or (counts[..., 0] > counts[..., 1]).any():
        raise ValueError("successes must lie in 0..episodes")
    rates = seed_rates(counts)
    mean = float(rates.mean())
    rng = np.random.default_rng(seed)
    s = counts.shape[0]
    pick = rng.integers(0, s, size=(resamples, s))  # [R, S] chosen seeds
    n = counts[..., 1][pick]  # [R, S, T]
    draws = rng.binomial(n, rates[pick]) / n
    stats = draws.mean(axis=(1, 2))
    alpha = (1 - level) / 2
    lo, hi = np.quantile(stats, [alpha, 1 - alpha])
    return mean, float(lo), float(hi)
