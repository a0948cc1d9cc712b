"""Action codec: continuous actions <-> integers in 0..B <-> space-separated text.

Pure numpy. It knows nothing of tokenizers or models: the model writes text, this
module turns that text back into actions and says exactly what it had to repair.

Encoding (VLA-0): per dimension ``k = round((a - low) / (high - low) * B)``, written
time-major (all D numbers of step 0, then step 1, ...) separated by single spaces.
Decoding: ``a = k / B * (high - low) + low``.

Unlike the reference parser, decoding clamps every integer to 0..B, so each decoded
action lies inside [low, high]; text with no usable number is a visible failure.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from vla0.errors import UserError

# Repair kinds reported by ActionCodec.decode.
STRAY_CHARACTERS = "stray_characters"  # text other than digits, spaces and signs
CLAMPED = "clamped"  # integers above B or below 0 clamped into 0..B
PARTIAL_STEP = "partial_step"  # trailing numbers that do not fill a whole step dropped
PADDED = "padded"  # fewer than H steps: last step repeated
TRUNCATED = "truncated"  # more than H steps: extra steps cut
NO_ACTION = "no_action"  # not even one whole step: failure, mid-range action returned

_NUMBER = re.compile(r"-?\d+")
_STRAY = re.compile(r"[^\d\s-]")


class CodecError(UserError, ValueError):
    """Bad statistics or bad actions given to the codec."""


@dataclass
class DecodeResult:
    """What ActionCodec.decode made of one text."""

    actions: np.ndarray  # [H, D] float64, always finite and inside [low, high]
    integers: np.ndarray  # [H, D] int64 in 0..B, after repair
    repairs: list[str] = field(default_factory=list)  # repair kinds, in order applied
    details: list[str] = field(default_factory=list)  # one human-readable line per repair

    @property
    def failed(self) -> bool:
        """True when the text held no whole action; ``actions`` is then mid-range."""
        return NO_ACTION in self.repairs

    @property
    def repaired(self) -> bool:
        return bool(self.repairs)


def _as_stat(name: str, value, dims: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise CodecError(f"{name} must be a non-empty 1-D sequence, got shape {arr.shape}")
    if dims is not None and arr.size != dims:
        raise CodecError(f"{name} has {arr.size} dimensions, expected {dims}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise CodecError(f"{name} is not finite in dimension(s) {bad.tolist()}: {arr[bad].tolist()}")
    return arr


class ActionCodec:
    """Maps action chunks ``[T, D]`` to text and back, with per-dimension min/max."""

    def __init__(self, low, high, bins: int = 1000):
        if not isinstance(bins, (int, np.integer)) or isinstance(bins, bool) or bins < 1:
            raise CodecError(f"bins must be a positive integer, got {bins!r}")
        self.low = _as_stat("low", low)
        self.high = _as_stat("high", high, dims=self.low.size)
        span = self.high - self.low
        flat = np.flatnonzero(span <= 0)
        if flat.size:
            raise CodecError(
                f"action dimension(s) {flat.tolist()} have max <= min "
                f"(low={self.low[flat].tolist()}, high={self.high[flat].tolist()}); "
                "a constant dimension cannot be encoded: drop it or widen its range"
            )
        self.bins = int(bins)
        self.span = span

    @property
    def action_dim(self) -> int:
        return self.low.size

    @property
    def midrange(self) -> np.ndarray:
        return (self.low + self.high) / 2.0

    def max_text_tokens(self, horizon: int) -> int:
        """Upper bound on characters of an encoded chunk (digits + separators)."""
        return horizon * self.action_dim * (len(str(self.bins)) + 1)

    # -- encoding -----------------------------------------------------------------
    def to_integers(self, actions) -> np.ndarray:
        """``[T, D]`` actions -> ``[T, D]`` integers in 0..B (out-of-range values clip)."""
        arr = np.asarray(actions, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[1] != self.action_dim:
            raise CodecError(f"actions must have shape [T, {self.action_dim}], got {arr.shape}")
        if not np.isfinite(arr).all():
            where = np.argwhere(~np.isfinite(arr))[:5].tolist()
            raise CodecError(f"actions contain NaN or inf at [step, dim] {where}")
        k = np.round((arr - self.low) / self.span * self.bins)
        return np.clip(k, 0, self.bins).astype(np.int64)

    def from_integers(self, integers) -> np.ndarray:
        k = np.clip(np.asarray(integers, dtype=np.float64), 0, self.bins)
        return k / self.bins * self.span + self.low

    def encode(self, actions) -> str:
        """``[T, D]`` actions -> ``"k k k ..."`` (T*D integers, time-major)."""
        return " ".join(str(int(k)) for k in self.to_integers(actions).reshape(-1))

    # -- decoding -----------------------------------------------------------------
    def decode(self, text: str, horizon: int) -> DecodeResult:
        """Text -> ``[horizon, D]`` actions. Never raises on model output."""
        if horizon < 1:
            raise CodecError(f"horizon must be >= 1, got {horizon}")
        d = self.action_dim
        repairs: list[str] = []
        details: list[str] = []

        def note(kind: str, detail: str) -> None:
            repairs.append(kind)
            details.append(detail)

        text = text if isinstance(text, str) else str(text)
        stray = _STRAY.findall(text)
        if stray:
            note(STRAY_CHARACTERS, f"ignored {len(stray)} stray character(s): {''.join(stray[:20])!r}")
        raw = [int(m) for m in _NUMBER.findall(text)]  # Python ints: any length, no overflow
        clamped = sum(not 0 <= v <= self.bins for v in raw)
        if clamped:
            note(CLAMPED, f"clamped {clamped} integer(s) into 0..{self.bins}")
        values = np.array([min(max(v, 0), self.bins) for v in raw], dtype=np.int64)
        steps = values.size // d
        if values.size % d:
            note(PARTIAL_STEP, f"dropped {values.size % d} trailing number(s) of an incomplete step")
        if steps == 0:
            note(NO_ACTION, f"found {values.size} number(s), fewer than one action of {d}")
            mid = np.full((horizon, d), self.bins / 2.0)
            return DecodeResult(self.from_integers(mid), np.round(mid).astype(np.int64), repairs, details)
        k = values[: steps * d].reshape(steps, d)
        if steps < horizon:
            note(PADDED, f"got {steps} of {horizon} steps; repeated the last step")
            k = np.concatenate([k, np.repeat(k[-1:], horizon - steps, axis=0)])
        elif steps > horizon:
            note(TRUNCATED, f"got {steps} of {horizon} steps; cut the extra steps")
            k = k[:horizon]
        return DecodeResult(self.from_integers(k), k, repairs, details)

    def whole_steps(self, text: str) -> np.ndarray:
        """The actions of the whole timesteps of ``text`` whose every number is complete (the
        beginning of a text being written): ``[k, D]``, k >= 0. They are the first k rows of what
        ``decode`` makes of any text that begins with ``text`` (the same clamping, no padding), so a
        streaming caller can act on them before the rest is written."""
        d = self.action_dim
        values = np.array([min(max(int(m), 0), self.bins) for m in _NUMBER.findall(text)], dtype=np.int64)
        steps = values.size // d
        return self.from_integers(values[: steps * d].reshape(steps, d))

    # -- persistence ----------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"low": self.low.tolist(), "high": self.high.tolist(), "bins": self.bins}

    @classmethod
    def from_dict(cls, d: dict) -> ActionCodec:
        return cls(d["low"], d["high"], bins=d["bins"])
