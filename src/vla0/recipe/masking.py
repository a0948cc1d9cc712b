"""Masked action augmentation, on token ids (pure numpy).

Per sample: with probability ``p_unmasked`` nothing is masked; otherwise draw
``p ~ Uniform(0, max_fraction)`` and pick ``int(n * p)`` of the ``n`` action-text tokens
uniformly without replacement (digits and spaces alike, one token per character). In the
input those positions become the token of ``?``; their labels leave the loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vla0.errors import UserError
from vla0.recipe.chat import IGNORE


@dataclass
class MaskingConfig:
    """Masked action augmentation (training only)."""

    enabled: bool = True
    p_unmasked: float = 0.1  # share of samples left untouched
    max_fraction: float = 0.4  # masked share of the action characters ~ Uniform(0, max_fraction)

    def __post_init__(self):
        if not 0 <= self.p_unmasked <= 1:
            raise UserError(f"p_unmasked must be in [0, 1], got {self.p_unmasked}")
        if not 0 <= self.max_fraction < 1:
            raise UserError(f"max_fraction must be in [0, 1), got {self.max_fraction}")


def mask_action_tokens(
    input_ids: np.ndarray,
    labels: np.ndarray,
    start: int,
    length: int,
    mask_id: int,
    cfg: MaskingConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Mask in place the action tokens ``[start, start + length)``; return the masked positions."""
    if not cfg.enabled or length == 0 or rng.random() < cfg.p_unmasked:
        return np.empty(0, np.int64)
    fraction = rng.uniform(0.0, cfg.max_fraction)
    positions = start + rng.choice(length, size=int(length * fraction), replace=False)
    input_ids[positions] = mask_id
    labels[positions] = IGNORE
    return np.sort(positions)
