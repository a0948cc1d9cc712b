"""Action decoding over a transformers VLM's KV cache: constrained greedy and exact speculative decoding.

One loop serves both. The prompt is prefilled exactly as ``transformers.generate`` prefills it
(the model's own ``_prepare_position_ids_for_generation`` and ``prepare_inputs_for_generation``,
so Qwen2.5-VL's 3-D rotary positions come from the model). Then every forward feeds each row
its pending token plus a draft (empty under ``greedy``), picks the greedy token under the
constraint at every fed position, keeps the longest draft prefix that greedy agrees with, takes
greedy's own token at the first disagreement and rolls the KV cache back past the rest. The
tokens chosen are the ones greedy would choose, so the output does not depend on the draft;
the draft only decides how many tokens one forward settles. ``docs/decoding.md`` has the
argument, the number grammar and the batching rules.

This module knows token ids and the shape of the action text (integers, single spaces,
end-of-turn); it knows nothing of images, the codec's values, policies or ensembling. It keeps
every row's state on the host; ``vla0.model.decode_device`` holds the batch on the device, with one
host-device synchronisation per forward.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from vla0.config import CONSTRAINTS
from vla0.errors import UserError, check_choice  # noqa: F401  (check_choice: also imported from here)
from vla0.model.decode_device import DeviceBatch
from vla0.model.decode_static import StaticBatch
from vla0.model.stats import DECODE_COUNTERS, DecodeStats  # noqa: F401  (DECODE_COUNTERS: also imported from here)

DECODES = ("greedy", "speculative")  # speculative: drafts from the previous chunk, the same tokens as greedy


@dataclass(frozen=True)
class ActionTokens:
    """The token ids the action text is written in: one per digit, the space, the end of turn."""

    digits: tuple[int, ...]  # id of "0" .. "9"
    space: int
    end: int

    @classmethod
    def from_chat(cls, chat) -> ActionTokens:
        """From a ``vla0.recipe.chat.ChatFormat``, which derived them from the tokenizer."""
        return cls(tuple(chat.char_ids[str(d)] for d in range(10)), chat.char_ids[" "], chat.end_of_turn_id)

    @property
    def ids(self) -> list[int]:
        """The output vocabulary of decoding, ascending (ties resolve to the lowest id, as in argmax)."""
        return sorted(set(self.digits) | {self.space, self.end})

    def encode(self, text: str) -> list[int]:
        return [self.space if c == " " else self.digits[int(c)] for c in text]


class TextState(NamedTuple):
    """Where a row stands in its action text."""

    numbers: int = 0  # numbers finished (closed by a space or the end of turn)
    digits: str = ""  # digits of the number being written
    done: bool = False  # end of turn emitted

    def after(self, token: int, vocab: ActionTokens) -> TextState:
        if token == vocab.end:
            return TextState(self.numbers + bool(self.digits), "", True)
        if token == vocab.space:
            return TextState(self.numbers + bool(self.digits), "", False)
        return TextState(self.numbers, self.digits + str(vocab.digits.index(token)), False)


class Constraint:
    """``tokens``: any action token anywhere (digits, space, end of turn), for a chunk of ``numbers``.

    A constraint is a table: a row of allowed output tokens (over ``ids``) per state, and
    ``state_id`` says which row a ``TextState`` is in, so the decode loop uploads the table once
    and then one small int per fed token."""

    free = True  # every action token always allowed: no mask needed

    def __init__(self, vocab: ActionTokens, numbers: int):
        self.vocab, self.numbers = vocab, numbers
        self.ids = vocab.ids

    @functools.cached_property
    def table(self) -> torch.Tensor:  # [states, len(ids)] bool
        return torch.ones(1, len(self.ids), dtype=torch.bool)

    def state_id(self, state: TextState) -> int:
        return 0

    def allowed(self, state: TextState) -> list[bool]:  # over ``ids``
        return self.table[self.state_id(state)].tolist()


class NumberGrammar(Constraint):
    """``grammar``: exactly ``numbers`` integers in 0..``bins`` as the codec writes them (no
    leading zeros), single spaces between them, then the end of turn. Nothing else is allowed,
    so the codec never has to repair the text."""

    free = False

    def __init__(self, vocab: ActionTokens, numbers: int, bins: int):
        super().__init__(vocab, numbers)
        self.bins = bins

    @functools.cached_property
    def table(self) -> torch.Tensor:
        """Row 0: done (nothing follows; any mask will do); then, for the number so far (none yet,
        then 0..B), two rows: it is not the last number, it is."""
        value = torch.arange(-1, self.bins + 1).unsqueeze(-1)  # [U, 1]; -1: no digit yet
        digit = torch.tensor([self.vocab.digits.index(t) if t in self.vocab.digits else -1 for t in self.ids])  # [V]
        space = torch.tensor([t == self.vocab.space for t in self.ids])
        end = torch.tensor([t == self.vocab.end for t in self.ids])
        # a first digit, or one more that keeps the number canonical (no leading zero) and <= B
        more = (value > 0) & (value * 10 + digit <= self.bins)
        digits = (digit >= 0) & torch.where(value < 0, digit <= self.bins, more)  # [U, V]
        started = value >= 0
        rows = torch.stack([digits | (space & started), digits | (end & started)], dim=1)  # [U, 2, V]
        return torch.cat([torch.ones(1, len(self.ids), dtype=torch.bool), rows.flatten(0, 1)])

    def state_id(self, state: TextState) -> int:
        if state.done:
            return 0
        # a number above B (only a draft the grammar rejects gets there) allows what B allows
        value = min(int(state.digits), self.bins) if state.digits else -1
        return 1 + 2 * (value + 1) + (state.numbers + 1 >= self.numbers)


def make_constraint(name: str, vocab: ActionTokens, numbers: int, bins: int) -> Constraint:
    check_choice("constraint", name, CONSTRAINTS)
    return Constraint(vocab, numbers) if name == "tokens" else NumberGrammar(vocab, numbers, bins)


def shifted_draft(previous_text: str | None, shift: int, dims: int, numbers: int) -> list[str]:
    """The previous chunk as a draft of this one: its numbers from timestep ``shift`` on (number
    ``i`` here is number ``i + shift * dims`` there), then its last whole timestep repeated up
    to ``numbers`` (actions change little from step to step). Empty for text without a whole step."""
    nums = (previous_text or "").split()
    whole = len(nums) // dims * dims
    if not whole or not all(n.isascii() and n.isdigit() for n in nums):
        return []
    rest, last = nums[shift * dims : whole], nums[whole - dims : whole]
    while len(rest) < numbers:
        rest += last
    return rest[:numbers]


def draft_tokens(state: TextState, draft: list[str], vocab: ActionTokens, total: int, stop: int) -> list[int]:
    """What the draft says comes after ``state``, aligned by numbers, not tokens: number ``i``
    of the text is number ``i`` of ``draft``. Mid-number, the draft number's remaining digits
    (by position) finish it. Each number is followed by its separator (a space, or the end of
    turn after number ``total``); the draft ends after number ``min(len(draft), stop)``."""
    n, out = state.numbers, []
    end = min(len(draft), stop)
    if state.done or n >= end:
        return out
    if state.digits:
        out += vocab.encode(draft[n][len(state.digits) :])
        n += 1
        out.append(vocab.end if n >= total else vocab.space)
    for number in draft[n:end]:
        n += 1
        out += vocab.encode(number) + [vocab.end if n >= total else vocab.space]
    return out


@dataclass
class _Row:
    draft: list[str]  # draft numbers (empty: greedy)
    state: TextState = TextState()
    out: list[int] = field(default_factory=list)
    stats: DecodeStats = field(default_factory=lambda: DecodeStats(model_calls=1))
    finished: bool = False
    pending: int | None = None  # the last generated token: not yet in the cache
    seen: set[int] = field(default_factory=set)  # output tokens in the sequence (for a repetition penalty)
    reported: int = 0  # numbers closed when ``on_numbers`` last heard of this row

    def push(self, token: int, vocab: ActionTokens, max_new: int, stop: int) -> None:
        self.out.append(token)
        self.seen.add(token)
        self.state = self.state.after(token, vocab)
        self.stats.generated_tokens += 1
        self.pending = token
        self.finished = self.state.done or self.state.numbers >= stop or len(self.out) >= max_new

    def budget(self, max_new: int) -> int:
        """Tokens one forward may feed: the pending token and a draft, all of which could be accepted."""
        return max_new - self.stats.generated_tokens

    def accept(self, greedy: list[int], draft: list[int], vocab: ActionTokens, max_new: int, stop: int) -> int:
        """Greedy's tokens after the pending token and each draft token: keep the draft while they
        agree, then greedy's own token. -> the slots just fed that hold this row's text."""
        self.stats.forward_passes += 1
        for j, token in enumerate(greedy[: len(draft) + 1]):
            match = j < len(draft) and token == draft[j]
            self.push(token, vocab, max_new, stop)
            self.stats.accepted_draft_tokens += match
            if self.finished or not match:
                return j + 1
        return len(draft) + 1

    def closed(self, vocab: ActionTokens) -> list[int]:
        """The ids of the text up to its last closed number: the digits of the open one, and the
        separators after the last closed one, left out."""
        ids = self.out[: len(self.out) - len(self.state.digits)]
        while ids and ids[-1] not in vocab.digits:
            ids = ids[:-1]
        return ids

    def text(self, vocab: ActionTokens, stop: int) -> list[int]:
        """The action text's ids: without the end of turn, or the space that closed number ``stop``."""
        closed = self.state.done or (self.state.numbers >= stop and self.out[-1] == vocab.space)
        return self.out[:-1] if closed else self.out


@torch.no_grad()
def decode(
    vlm,
    batch: dict,
    vocab: ActionTokens,
    constraint: Constraint,
    *,
    max_new: int,
    stop_numbers: int | None = None,
    drafts: list[list[str]] | None = None,
    on_numbers: Callable[[int, int, list[int]], None] | None = None,
    use_cache: bool = True,
    static: bool = False,
    compile: bool = False,
) -> tuple[list[list[int]], list[DecodeStats]]:
    """Greedy decoding of a left-padded batch under ``constraint``, speculating from ``drafts``
    (draft numbers per row, see ``shifted_draft``; None or empty: plain greedy).

    ``on_numbers(i, numbers, ids)`` (streaming) is called after every forward in which row ``i``
    closed numbers: how many it has closed and the ids of its text up to the last of them. A
    number is closed only by the token after it (a space or the end of turn), so those ids are a
    prefix of the row's final text. An exception it raises ends the decode (a cancellation).

    A row stops at the end of turn, after ``max_new`` tokens, or once ``stop_numbers`` numbers
    are closed (one-step decoding). The model's ``generation_config.repetition_penalty`` applies
    as ``generate`` applies it (Qwen's Instruct models ship 1.05). Returns per row the new token
    ids (without the end of turn or the space that closed number ``stop_numbers``) and its
    ``DecodeStats``. Each forward synchronises host and device once (``vla0.model.decode_device``).
    ``static``: a preallocated cache and bucketed widths; ``compile``: those forwards through
    ``torch.compile`` (implies ``static``; ``vla0.model.decode_static``). The same tokens."""
    ids = constraint.ids
    stop = stop_numbers if stop_numbers is not None else sys.maxsize
    penalty = _repetition_penalty(vlm)
    rows = [_Row(list(d or [])) for d in (drafts or [None] * batch["input_ids"].shape[0])]
    table = None if constraint.free else constraint.table
    if (static or compile) and use_cache:
        run = StaticBatch(vlm, batch, ids, table, penalty, budget=max_new, compile=compile)
    else:
        run = DeviceBatch(vlm, batch, ids, use_cache, table, penalty)
    choice, prompt_seen = run.prefill(constraint.state_id(TextState()))
    for row, seen in zip(rows, prompt_seen or []):  # the tokens the penalty counts: the prompt, not its padding
        row.seen = {ids[i] for i in seen}
    active, drafted = rows, [[] for _ in rows]
    while True:
        valid = [r.accept([ids[c] for c in cs], d, vocab, max_new, stop) for r, cs, d in zip(active, choice, drafted)]
        if on_numbers is not None:
            for i, row in enumerate(rows):
                if row.state.numbers > row.reported:
                    row.reported = row.state.numbers
                    on_numbers(i, row.reported, row.closed(vocab))
        run.settle(valid, [r.finished for r in active])
        active = [r for r in active if not r.finished]
        if not active:
            break
        # each row its pending token and its draft, as far as its token budget goes
        fed = [
            [r.pending, *draft_tokens(r.state, r.draft, vocab, constraint.numbers, stop)][: r.budget(max_new)]
            for r in active
        ]
        drafted = [f[1:] for f in fed]
        states = (
            None if constraint.free else [_state_ids(constraint, r.state, d, vocab) for r, d in zip(active, drafted)]
        )
        seen = [_seen_bits(r.seen, d, ids) for r, d in zip(active, drafted)] if penalty != 1.0 else None
        choice = run.forward(fed, states, seen)
    return [r.text(vocab, stop) for r in rows], [r.stats for r in rows]


# generation_config settings that make generate's greedy choice differ from the plain argmax
_UNSUPPORTED = (
    "no_repeat_ngram_size",
    "bad_words_ids",
    "suppress_tokens",
    "begin_suppress_tokens",
    "sequence_bias",
    "min_new_tokens",
    "min_length",
    "exponential_decay_length_penalty",
    "forced_eos_token_id",
)


def _repetition_penalty(vlm) -> float:
    """The model's ``generation_config.repetition_penalty`` (1: none). The other settings that
    change greedy decoding are refused, not silently dropped."""
    config = getattr(vlm, "generation_config", None)
    for name in _UNSUPPORTED:
        value = getattr(config, name, None)
        if value not in (None, 0, [], {}):
            raise UserError(
                f"the model's generation_config.json sets {name}={value!r}, which changes greedy decoding "
                "and vla0 does not apply; remove it from the checkpoint's generation_config.json"
            )
    return float(getattr(config, "repetition_penalty", None) or 1.0)


def _seen_bits(seen: set[int], draft: list[int], ids: list[int]) -> list[int]:
    """Which output tokens the repetition penalty hits after the pending token and after each
    draft prefix (those already in the sequence at that position), as bit fields: bit i for ``ids[i]``."""
    bit = {t: 1 << i for i, t in enumerate(ids)}
    field = sum(bit[t] for t in seen)
    out = [field]
    for t in draft:
        field |= bit[t]
        out.append(field)
    return out


def _state_ids(constraint: Constraint, state: TextState, draft: list[int], vocab: ActionTokens) -> list[int]:
    """The constraint's state after the pending token and after each draft prefix: the states
    greedy would be in at each fed position if it accepted the draft up to there."""
    out = [constraint.state_id(state)]
    for t in draft:
        state = state.after(t, vocab)
        out.append(constraint.state_id(state))
    return out
