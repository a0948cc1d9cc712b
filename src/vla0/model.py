"""The VLA-0 model: an unchanged transformers VLM with two verbs, ``loss`` and ``generate``.

``VLA0Model`` owns the VLM, its processor and the ``PolicyConfig``. It turns samples
(dicts of camera images, instruction, optional state and target actions) into batches,
computes the cross-entropy on the assistant's action tokens, and generates action text
greedily, constrained to digits, space and end-of-turn. It knows nothing of datasets,
simulators or ensembling.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vla0.chat import IGNORE, ChatFormat, render
from vla0.codec import ActionCodec, DecodeResult
from vla0.config import PolicyConfig
from vla0.errors import UserError
from vla0.images import prepare_images
from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.masking import mask_action_tokens
from vla0.prompt import build_messages, system_prompt


class AllowedTokens:
    """Logits processor: every token outside ``allowed_ids`` gets -inf. Built once."""

    def __init__(self, allowed_ids: list[int]):
        self.allowed = torch.tensor(allowed_ids, dtype=torch.long)
        self._mask: torch.Tensor | None = None

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if self._mask is None or self._mask.shape[-1] != scores.shape[-1] or self._mask.device != scores.device:
            mask = torch.full((scores.shape[-1],), float("-inf"), device=scores.device)
            mask[self.allowed.to(scores.device)] = 0.0
            self._mask = mask
        return scores + self._mask.to(scores.dtype)


def load_vlm(name_or_path: str, dtype=None, device=None):
    """Any chat VLM that transformers loads, by hub id or folder -> (model, processor)."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    if not name_or_path:
        raise UserError("no model given: pass --model (a hub id or a folder, e.g. one made by `vla0 make-tiny-model`)")
    looks_local = name_or_path.startswith((".", "/", "~")) or Path(name_or_path).exists()
    if looks_local and not Path(name_or_path).expanduser().is_dir():
        raise UserError(f"model folder {name_or_path} does not exist")
    try:
        processor = AutoProcessor.from_pretrained(name_or_path)
        vlm = AutoModelForImageTextToText.from_pretrained(name_or_path, dtype=dtype or torch.float32)
    except (OSError, ValueError) as e:
        raise UserError(f"cannot load the VLM {name_or_path!r}: {str(e).splitlines()[0]}") from e
    if not hasattr(processor, "image_processor"):
        raise UserError(f"{name_or_path} has no image processor (transformers loaded only {type(processor).__name__})")
    if device is not None:
        vlm.to(device)
    return vlm, processor


def pin_image_size(processor, height: int, width: int) -> None:
    """Fix the processor's resize to exactly ``height x width`` pixels (min = max pixels)."""
    ip = processor.image_processor
    size = getattr(ip, "size", None)
    if isinstance(size, dict) and "shortest_edge" in size:  # Qwen2-VL style: pixel budget
        ip.size = {"shortest_edge": height * width, "longest_edge": height * width}
        for attr in ("min_pixels", "max_pixels"):
            if hasattr(ip, attr):
                setattr(ip, attr, height * width)


class VLA0Model:
    def __init__(self, vlm, processor, config: PolicyConfig):
        self.vlm = vlm
        self.processor = processor
        self.config = config
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.chat = ChatFormat.from_processor(processor)
        self.codec: ActionCodec = config.action.codec()
        pin_image_size(processor, *config.images.image_shape)
        self.system = system_prompt(config.action.horizon, self.codec.action_dim, config.action.bins)
        n_img = config.images.num_images
        vid = config.prompt.add_vision_id
        self.add_vision_id = n_img > 1 if vid is None else vid
        self.logits_processor = AllowedTokens(self.chat.allowed_ids)
        self._fast_loss = hasattr(vlm, "model") and vlm.get_output_embeddings() is not None
        self._state_codec = None
        if config.prompt.use_state:
            if config.prompt.state_low is None:
                raise UserError("prompt.use_state needs the state statistics (state_low/state_high)")
            self._state_codec = ActionCodec(config.prompt.state_low, config.prompt.state_high, config.action.bins)

    @classmethod
    def from_pretrained(cls, name_or_path: str, config: PolicyConfig, dtype=None, device=None) -> "VLA0Model":
        vlm, processor = load_vlm(name_or_path, dtype=dtype, device=device)
        return cls(vlm, processor, config)

    @property
    def device(self) -> torch.device:
        return next(self.vlm.parameters()).device

    # -- samples -> tokens ------------------------------------------------------------
    def prompt_text(self, instruction: str, state=None) -> str:
        state_text = None
        if self._state_codec is not None:
            if state is None:
                raise UserError("this policy was trained with the state in the prompt: obs['state'] is required")
            state_text = "State: " + self._state_codec.encode(np.asarray(state, np.float64)[None])
        msgs = build_messages(self.system, self.config.images.num_images, instruction, state_text)
        return render(self.processor, msgs, generation_prompt=True, add_vision_id=self.add_vision_id)

    def encode(self, sample: dict, train: bool = False, rng: np.random.Generator | None = None) -> dict:
        """One sample -> token ids (+ labels when it has ``actions``) and vision tensors."""
        if not isinstance(sample.get(INSTRUCTION), str):
            raise UserError(f"the observation needs an {INSTRUCTION!r} string")
        rng = rng if rng is not None else np.random.default_rng()
        images = prepare_images(sample[IMAGES], self.config.images, train=train, rng=rng)
        text = self.prompt_text(sample[INSTRUCTION], sample.get(STATE))
        enc = self.processor(text=[text], images=[images], return_tensors="pt")
        prompt_ids = enc.pop("input_ids")[0].tolist()
        enc.pop("attention_mask", None)
        n = len(prompt_ids)
        token_extras = {k: v[0] for k, v in enc.items() if v.ndim == 2 and v.shape == (1, n)}
        vision = {k: v for k, v in enc.items() if k not in token_extras}
        feat = {"vision": vision, "token_extras": token_extras}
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
        """Pad a list of encoded samples into one batch of tensors."""
        length = max(len(f["input_ids"]) for f in feats)
        batch_size = len(feats)
        ids = torch.full((batch_size, length), self.chat.pad_id, dtype=torch.long)
        attn = torch.zeros((batch_size, length), dtype=torch.long)
        has_labels = "labels" in feats[0]
        labels = torch.full((batch_size, length), IGNORE, dtype=torch.long) if has_labels else None
        extras = {k: torch.zeros((batch_size, length), dtype=v.dtype) for k, v in feats[0]["token_extras"].items()}
        for i, f in enumerate(feats):
            n = len(f["input_ids"])
            sl = slice(length - n, length) if padding_side == "left" else slice(0, n)
            ids[i, sl] = torch.from_numpy(f["input_ids"])
            attn[i, sl] = 1
            if has_labels:
                labels[i, sl] = torch.from_numpy(f["labels"])
            for k, v in f["token_extras"].items():
                extras[k][i, sl.start : sl.start + len(v)] = v  # prompt part; action tokens are text
        batch = {"input_ids": ids, "attention_mask": attn, **extras}
        for k in feats[0]["vision"]:
            batch[k] = torch.cat([f["vision"][k] for f in feats], dim=0)
        if has_labels:
            batch["labels"] = labels
        return batch

    def _to_device(self, batch: dict) -> dict:
        dtype = next(self.vlm.parameters()).dtype
        out = {}
        for k, v in batch.items():
            v = v.to(self.device)
            out[k] = v.to(dtype) if v.is_floating_point() else v
        return out

    # -- the two verbs ----------------------------------------------------------------
    def loss(self, batch: dict, reduction: str = "mean") -> torch.Tensor:
        """Cross-entropy on the supervised (assistant) tokens. ``reduction="sum"`` for accumulation."""
        batch = self._to_device(batch)
        labels = batch.pop("labels")
        targets = labels[:, 1:]
        keep = targets != IGNORE
        if self._fast_loss:
            # Only supervised positions go through the (vocabulary-sized) output layer.
            hidden = self.vlm.model(**batch, use_cache=False).last_hidden_state[:, :-1]  # [B, L-1, Hd]
            logits = self.vlm.get_output_embeddings()(hidden[keep])  # [N, V]
        else:
            logits = self.vlm(**batch, use_cache=False).logits[:, :-1][keep]
        return F.cross_entropy(logits.float(), targets[keep], reduction=reduction)

    @torch.no_grad()
    def generate_ids(self, batch: dict, use_cache: bool = True, max_new_tokens: int | None = None) -> list[list[int]]:
        """Greedy, constrained generation for a left-padded batch -> new token ids per sample."""
        batch = self._to_device(batch)
        batch.pop("labels", None)
        max_new = max_new_tokens or self.codec.max_text_tokens(self.config.action.horizon) + len(self.chat.end_ids)
        out = self.vlm.generate(
            **batch,
            logits_processor=[self.logits_processor],
            do_sample=False,
            num_beams=1,
            max_new_tokens=max_new,
            eos_token_id=self.chat.end_of_turn_id,
            pad_token_id=self.chat.pad_id,
            use_cache=use_cache,
            temperature=None,
            top_p=None,
            top_k=None,
        )
        new = out[:, batch["input_ids"].shape[1] :].tolist()
        eot = self.chat.end_of_turn_id
        return [row[: row.index(eot)] if eot in row else row for row in new]

    def predict(self, samples: list[dict], use_cache: bool = True) -> tuple[list[DecodeResult], list[str]]:
        """Observations -> decoded action chunks ``[H, D]`` (with repair records) and raw texts."""
        was_training = self.vlm.training
        self.vlm.eval()
        try:
            feats = [self.encode({**s, "actions": None}, train=False) for s in samples]
            ids = self.generate_ids(self.collate(feats, padding_side="left"), use_cache=use_cache)
        finally:
            self.vlm.train(was_training)
        texts = [self.tokenizer.decode(row, skip_special_tokens=True) for row in ids]
        return [self.codec.decode(t, self.config.action.horizon) for t in texts], texts

    # -- persistence ------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path) -> None:
        """Weights (safetensors), processor and vla0 config: everything the policy needs."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.vlm.save_pretrained(folder)
        self.processor.save_pretrained(folder)
        self.config.save(folder)
