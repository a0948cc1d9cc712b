"""Token-level view of the chat template: where the assistant's text sits, which token ends
the turn, and the ids of the characters the action text is written in.

Everything is derived once, from the processor's own chat template and tokenizer, by
rendering a conversation with a sentinel assistant message: no hard-coded ids or offsets.
A training sequence is then assembled from pieces without rendering the prompt twice:

  [prompt (template, generation prompt) | lead | action text | end-of-turn | trailer]
  labels:  -100 ...                      -100   action ids    end-of-turn    -100
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vla0.errors import UserError, one_line
from vla0.recipe.prompt import build_messages

IGNORE = -100  # label of tokens outside the loss
_SENTINEL = "SENTINEL"
_ACTION_CHARS = "0123456789 "
_PROBE_ACTION = "0 12 345 1000 7 99"  # numbers of 1-4 digits, as the codec writes them


def _tokenizer(processor):
    return getattr(processor, "tokenizer", processor)


@dataclass
class ChatFormat:
    lead_ids: list[int]  # tokens between the generation prompt and the assistant text (often none)
    end_ids: list[int]  # supervised tokens after the text, ending with the end-of-turn token
    trailer_ids: list[int]  # unsupervised tokens after end-of-turn (e.g. a newline)
    end_of_turn_id: int
    char_ids: dict[str, int]  # "0".."9", " " -> token id
    mask_id: int  # token of "?" (masked action augmentation)
    pad_id: int

    @property
    def allowed_ids(self) -> list[int]:
        """What constrained decoding may emit: digits, space, end-of-turn."""
        return sorted(set(self.char_ids.values()) | {self.end_of_turn_id})

    @classmethod
    def from_processor(cls, processor) -> ChatFormat:
        tok = _tokenizer(processor)
        if getattr(processor, "chat_template", None) is None and getattr(tok, "chat_template", None) is None:
            raise UserError("the processor has no chat template; vla0 needs a chat VLM")

        def ids(text: str) -> list[int]:
            return tok.encode(text, add_special_tokens=False)

        msgs = build_messages("S", 1, "I", action_text=_SENTINEL)
        full = render(processor, msgs, generation_prompt=False)
        prefix = render(processor, msgs[:-1], generation_prompt=True)
        if not full.startswith(prefix) or _SENTINEL not in full[len(prefix) :]:
            raise UserError("cannot locate the assistant turn in this chat template")
        tail = full[len(prefix) :]
        lead, after = tail.split(_SENTINEL, 1)
        after_ids = ids(after)
        special = set(tok.all_special_ids)
        ends = [i for i, t in enumerate(after_ids) if t in special]
        if not ends:
            raise UserError(f"no end-of-turn token after the assistant text: {after!r}")
        k = ends[0] + 1
        char_ids = {}
        for c in _ACTION_CHARS + "?":
            t = ids(c)
            if len(t) != 1:
                raise UserError(f"the tokenizer splits {c!r} into {len(t)} tokens; VLA-0 needs one token each")
            char_ids[c] = t[0]
        # Single characters are not enough: a BPE that merges digits (GPT-2's) encodes " 345" as one
        # token that constrained decoding forbids, so the trained text could never be written.
        got = ids(_PROBE_ACTION)
        want = [char_ids[c] for c in _PROBE_ACTION]
        if got != want:
            pieces = [tok.decode([t]) for t in got]
            raise UserError(
                f"the tokenizer writes the action text {_PROBE_ACTION!r} as {pieces}, not one token per character; "
                "VLA-0 needs a tokenizer with single-digit pre-tokenisation, e.g. Qwen2's or SmolVLM's "
                "(digits and spaces split before BPE)"
            )
        pad = tok.pad_token_id if tok.pad_token_id is not None else after_ids[ends[0]]
        fmt = cls(
            ids(lead),
            after_ids[:k],
            after_ids[k:],
            after_ids[ends[0]],
            {c: char_ids[c] for c in _ACTION_CHARS},
            char_ids["?"],
            pad,
        )
        # The pieces must tokenize as the whole does, or the labels would be misaligned.
        probe = "12 0 345"
        whole = ids(prefix + lead + probe + after)
        parts = ids(prefix) + fmt.lead_ids + ids(probe) + after_ids
        if whole != parts:
            raise UserError("this tokenizer merges the action text with the chat template around it")
        return fmt

    def action_ids(self, tokenizer, text: str) -> list[int]:
        return tokenizer.encode(text, add_special_tokens=False)

    def assemble(self, prompt_ids: list[int], action_ids: list[int]) -> tuple[np.ndarray, np.ndarray, int]:
        """Prompt + action -> (input_ids, labels, index of the first action token)."""
        start = len(prompt_ids) + len(self.lead_ids)
        input_ids = np.array(prompt_ids + self.lead_ids + action_ids + self.end_ids + self.trailer_ids, np.int64)
        labels = np.full(input_ids.shape, IGNORE, np.int64)
        labels[start : start + len(action_ids) + len(self.end_ids)] = action_ids + self.end_ids
        return input_ids, labels, start


def render(processor, messages: list[dict], generation_prompt: bool, add_vision_id: bool = False) -> str:
    """Render messages with the processor's chat template (text, not tokens)."""
    import jinja2

    kwargs = {"add_vision_id": True} if add_vision_id else {}
    try:
        return processor.apply_chat_template(
            messages, tokenize=False, add_generation_prompt=generation_prompt, **kwargs
        )
    except jinja2.TemplateError as e:  # compiled on first use: a broken chat_template.jinja
        raise template_error(getattr(_tokenizer(processor), "name_or_path", "") or "the processor", e) from None


def template_error(folder: Path | str, e: Exception) -> UserError:
    """A chat template transformers could not compile, as one line naming where it is."""
    path = Path(folder) / "chat_template.jinja"
    where = str(path) if path.is_file() else f"the chat template of {folder} (tokenizer_config.json)"
    line = f", line {e.lineno}" if getattr(e, "lineno", None) else ""
    return UserError(f"{where}{line} is not a valid chat template: {one_line(e)}")
