"""The ablation variants of the paper's Table 2: each one a set of ``vla0 train`` / ``vla0 eval``
flags that differs from ``full`` in one setting, and the goal-blind baseline of Meta-World."""

from __future__ import annotations

import shlex
from dataclasses import dataclass

from vla0.errors import UserError


@dataclass(frozen=True)
class Variant:
    name: str
    what: str  # the one setting that differs from full, in words
    train: tuple[str, ...] = ()  # flags appended to `vla0 train`
    eval: tuple[str, ...] = ()  # flags appended to `vla0 eval`
    paper: float | None = None  # the paper's LIBERO average (Table 2), for reference

    @property
    def training(self) -> str:
        """The name of the trained model it evaluates (variants with equal train flags share one)."""
        return "full" if not self.train else self.name

    @property
    def flags(self) -> str:
        parts = [f"train: {shlex.join(self.train)}"] if self.train else []
        parts += [f"eval: {shlex.join(self.eval)}"] if self.eval else []
        return "; ".join(parts) or "-"


VARIANTS = {v.name: v for v in (
    Variant("full", "the whole recipe", paper=94.7),
    Variant("no-ensemble", "no temporal ensembling at evaluation (the full model)", eval=("--ensemble", "none"),
            paper=92.0),
    Variant("no-masking", "no masked action augmentation in training", train=("--policy.masking.enabled", "false"),
            paper=93.5),
    Variant("bins-250", "B = 250 action bins", train=("--policy.action.bins", "250"), paper=93.2),
    Variant("bins-4000", "B = 4000 action bins", train=("--policy.action.bins", "4000"), paper=94.2),
    Variant("untiled", "cameras as separate images, not tiled into one", train=("--policy.images.tile", "false"),
            paper=94.5),
)}  # fmt: skip
PAPER_FULL = 94.7
# Meta-World's baseline: replays training demo 0 of the task open-loop, blind to where the goal is
GOAL_BLIND = Variant("goal-blind", "replays a training demo open-loop (`vla0 eval metaworld --policy blind`)")


def parse_variants(text: str | list[str]) -> list[Variant]:
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise UserError(f"unknown variant {', '.join(unknown)}: choose from {', '.join(VARIANTS)}")
    if not names:
        raise UserError("--variants is empty")
    if len(set(names)) != len(names):
        raise UserError(f"--variants names a variant twice: {text}")
    return [VARIANTS[n] for n in names]
