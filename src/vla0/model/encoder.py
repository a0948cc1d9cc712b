"""Samples -> token ids and vision tensors, and batches of them. No model weights here.

The same ``SampleEncoder`` serves training (in DataLoader workers: it pickles without the
VLM) and the policy at run time, so prompts, image transforms and label masks cannot drift
apart. A sample is the observation dict of ``vla0.keys`` plus optional ``actions [H, D]``.
"""

from __future__ import annotations

import numpy as np
import torch

from vla0.config import PolicyConfig
from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.model.families import family_of, pin_image_size
from vla0.recipe.chat import IGNORE, ChatFormat, render
from vla0.recipe.codec import ActionCodec
from vla0.recipe.images import prepare_images
from vla0.recipe.masking import mask_action_tokens
from vla0.recipe.prompt import build_messages, system_prompt

# A VLA-0 prompt is a few hundred tokens; a prompt past this is a mistake even where the model has more positions.
MAX_SEQUENCE_TOKENS = 8192


class SampleEncoder:
    def __init__(self, processor, config: PolicyConfig, max_positions: int | None = None):
        self.processor = processor
        # the model's positions (text_config.max_position_embeddings), capped at a sane bound
        self.max_tokens = min(max_positions or MAX_SEQUENCE_TOKENS, MAX_SEQUENCE_TOKENS)
        self.config = config
        self.tokenizer = getattr(processor, "tokenizer", processor)
        if not config.images.cameras:
            raise UserError("the policy config names no camera")
        self.chat = ChatFormat.from_processor(processor)
        self.codec: ActionCodec = config.action.codec()
        pin_image_size(processor, *config.images.image_shape)  # the size rule is the processor's: a UserError
        self.max_new_tokens = self.codec.max_text_tokens(config.action.horizon) + len(self.chat.end_ids)
        self.system = system_prompt(config.action.horizon, self.codec.action_dim, config.action.bins)
        vid = config.prompt.add_vision_id
        has_ids = family_of(processor).has_vision_ids(processor)  # Qwen's templates know "Picture N:"; SmolVLM's not
        if vid and not has_ids:
            raise UserError(
                f'the chat template of {type(processor).__name__} has no vision ids ("Picture N:"); '
                "set policy.prompt.add_vision_id false"
            )
        self.add_vision_id = (config.images.num_images > 1 and has_ids) if vid is None else vid
        self.state_codec = None
        if config.prompt.use_state:
            if config.prompt.state_low is None:
                raise UserError("prompt.use_state needs the state statistics (state_low/state_high)")
            self.state_codec = ActionCodec(config.prompt.state_low, config.prompt.state_high, config.action.bins)

    def prompt_text(self, instruction: str, state=None) -> str:
        state_text = None
        if self.state_codec is not None:
            if state is None:
                raise UserError("this policy was trained with the state in the prompt: obs['state'] is required")
            state = np.asarray(state, np.float64).reshape(-1)
            want = self.state_codec.action_dim
            if state.size != want:
                raise UserError(f"obs['state'] has {state.size} values; this policy was trained with states of {want}")
            state_text = "State: " + self.state_codec.encode(state.reshape(1, -1))
        msgs = build_messages(self.system, self.config.images.num_images, instruction, state_text)
        return render(self.processor, msgs, generation_prompt=True, add_vision_id=self.add_vision_id)

    def encode(self, sample: dict, train: bool = False, rng: np.random.Generator | None = None) -> dict:
        """One sample -> token ids (+ labels when it has ``actions``) and vision tensors."""
        if not isinstance(sample.get(INSTRUCTION), str):
            raise UserError(f"the observation needs an {INSTRUCTION!r} string")
        if not isinstance(sample.get(IMAGES), dict):
            raise UserError(f"the observation needs {IMAGES!r}: a dict of camera name -> HxWx3 image")
        rng = rng if rng is not None else np.random.default_rng()
        images = prepare_images(sample[IMAGES], self.config.images, train=train, rng=rng)
        text = self.prompt_text(sample[INSTRUCTION], sample.get(STATE))
        enc = self.processor(text=[text], images=[images], return_tensors="pt")
        prompt_ids = enc.pop("input_ids")[0].tolist()
        enc.pop("attention_mask", None)
        n = len(prompt_ids)
        if n + self.max_new_tokens > self.max_tokens:
            raise UserError(
                f"the prompt is {n} tokens (instruction of {len(sample[INSTRUCTION])} characters); with "
                f"{self.max_new_tokens} action tokens that exceeds the limit of {self.max_tokens}"
            )
        token_extras = {k: v[0] for k, v in enc.items() if v.ndim == 2 and v.shape == (1, n)}
        feat = {"vision": {k: v for k, v in enc.items() if k not in token_extras}, "token_extras": token_extras}
        if sample.get("actions") is None:
            feat["input_ids"] = np.array(prompt_ids + self.chat.lead_ids, np.int64)
            return feat
        action_ids = self.chat.action_ids(self.tokenizer, self.codec.encode(sample["actions"]))
        input_ids, labels, start = self.chat.assemble(prompt_ids, action_ids)
        if train:
            mask_action_tokens(input_ids, labels, start, len(action_ids), self.chat.mask_id, self.config.masking, rng)
        feat.update(input_ids=input_ids, labels=labels)
        return feat

    def collate(self, feats: list[dict], padding_side: str = "right") -> dict:
        """Pad encoded samples into one batch: right padding to train, left to generate."""
        length = max(len(f["input_ids"]) for f in feats)
        n = len(feats)
        ids = torch.full((n, length), self.chat.pad_id, dtype=torch.long)
        attn = torch.zeros((n, length), dtype=torch.long)
        has_labels = "labels" in feats[0]
        labels = torch.full((n, length), IGNORE, dtype=torch.long) if has_labels else None
        extras = {k: torch.zeros((n, length), dtype=v.dtype) for k, v in feats[0]["token_extras"].items()}
        for i, f in enumerate(feats):
            m = len(f["input_ids"])
            start = length - m if padding_side == "left" else 0
            ids[i, start : start + m] = torch.from_numpy(f["input_ids"])
            attn[i, start : start + m] = 1
            if has_labels:
                labels[i, start : start + m] = torch.from_numpy(f["labels"])
            for k, v in f["token_extras"].items():  # cover the prompt; the action tokens are plain text
                extras[k][i, start : start + len(v)] = v
        batch = {"input_ids": ids, "attention_mask": attn, **extras}
        for k in feats[0]["vision"]:
            batch[k] = torch.cat([f["vision"][k] for f in feats], dim=0)
        if has_labels:
            batch["labels"] = labels
        return batch
