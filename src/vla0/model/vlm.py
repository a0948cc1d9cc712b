"""The VLA-0 model: an unchanged transformers VLM with two verbs, ``loss`` and ``predict_chunks``.

``VLA0Model`` owns the VLM, its processor and the ``PolicyConfig``. It turns samples
(dicts of camera images, instruction, optional state and target actions) into batches,
computes the cross-entropy on the assistant's action tokens, and generates action text
greedily under the config's constraint (``vla0.model.decode``: digits, space and end-of-turn, or the
codec's number grammar), optionally speculating from a previous chunk. It knows nothing of
datasets, simulators or ensembling.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vla0.config import PolicyConfig
from vla0.errors import UserError, check_choice, one_line
from vla0.model.decode import DECODES, ActionTokens, DecodeStats, make_constraint, shifted_draft
from vla0.model.decode import decode as decode_batch
from vla0.model.devices import as_device
from vla0.model.encoder import SampleEncoder
from vla0.model.families import body_and_head
from vla0.recipe.chat import IGNORE
from vla0.recipe.codec import ActionCodec, DecodeResult
from vla0.storage.records import read_json


class AllowedTokens:
    """Logits processor: every token outside ``allowed_ids`` gets -inf. Built once. vla0 decodes
    with ``vla0.model.decode``; this is the ``transformers.generate`` reference its tests compare with."""

    def __init__(self, allowed_ids: list[int]):
        self.allowed = torch.tensor(allowed_ids, dtype=torch.long)
        self._mask: torch.Tensor | None = None

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        if self._mask is None or self._mask.shape[-1] != scores.shape[-1] or self._mask.device != scores.device:
            mask = torch.full((scores.shape[-1],), float("-inf"), device=scores.device)
            mask[self.allowed.to(scores.device)] = 0.0
            self._mask = mask
        return scores + self._mask.to(scores.dtype)


def check_folder_files(folder: Path) -> None:
    """config.json and the safetensors headers readable, or one line naming the broken file."""
    from safetensors import safe_open

    cfg = folder / "config.json"
    if not cfg.is_file():
        raise UserError(f"{folder} has no config.json: not a transformers model folder")
    _check_model_type(cfg, read_json(cfg, need_object=True))
    _check_processor_files(folder)
    weights = sorted(folder.glob("*.safetensors"))
    if not weights and not list(folder.glob("*.bin")):
        raise UserError(f"{folder} holds no weights (*.safetensors)")
    for w in weights:
        try:
            with safe_open(str(w), "pt") as f:
                f.keys()
        except Exception as e:  # SafetensorError is not exported under a stable name
            raise UserError(f"{w} is not a readable safetensors file ({e}); it may be truncated or empty") from e


def _check_model_type(path: Path, config: dict) -> None:
    """config.json's model_type is a vision-language model of transformers, and the one its weights were
    saved as (its ``architectures``): checked before transformers, which for weights of another family
    prints a report of every weight that does not fit before anything can say what is wrong."""
    from transformers.models.auto.configuration_auto import CONFIG_MAPPING_NAMES
    from transformers.models.auto.modeling_auto import MODEL_FOR_IMAGE_TEXT_TO_TEXT_MAPPING_NAMES as VLMS

    model_type = config.get("model_type")
    if not isinstance(model_type, str) or not model_type:
        raise UserError(f"{path} has no model_type: not a transformers model config")
    if model_type not in VLMS:
        what = (
            "not a vision-language (image-text-to-text) model"
            if model_type in CONFIG_MAPPING_NAMES
            else ("a model type this transformers does not know")
        )
        raise UserError(
            f"{path}: model_type {model_type!r} is {what}; vla0 needs a chat VLM (e.g. qwen2_5_vl, qwen3_vl, smolvlm)"
        )
    saved = config.get("architectures")
    others = [a for a in saved if a in VLMS.values() and a != VLMS[model_type]] if isinstance(saved, list) else []
    if others:
        raise UserError(
            f"{path}: model_type {model_type!r} is transformers' {VLMS[model_type]}, but its weights were "
            f"saved from {others[0]} (its architectures): was model_type edited?"
        )


PROCESSOR_JSON = (
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
    "vocab.json",
    "preprocessor_config.json",
    "processor_config.json",
    "chat_template.json",
    "generation_config.json",
)


def _check_processor_files(folder: Path) -> None:
    """The tokenizer's and processor's JSON files parse, or one line naming the broken file
    (transformers' own errors name none)."""
    for name in PROCESSOR_JSON:
        path = folder / name
        if path.is_file():
            read_json(path)


def _check_loading_info(name: str, info: dict) -> None:
    """Every weight of the model came from the checkpoint and every checkpoint weight was used."""
    problems = []
    for key, what in (
        ("missing_keys", "missing from the weights"),
        ("unexpected_keys", "not used by the model"),
        ("mismatched_keys", "of the wrong shape"),
    ):
        keys = sorted(str(k if isinstance(k, str) else k[0]) for k in info.get(key) or [])
        if keys:
            problems.append(f"{len(keys)} weight(s) {what} (e.g. {keys[0]})")
    if problems:
        raise UserError(f"the weights in {name} do not match its config.json: {'; '.join(problems)}")


def load_vlm(name_or_path: str, dtype=None, device=None, strict: bool | None = None):
    """Any chat VLM that transformers loads, by hub id or folder -> (model, processor).

    ``dtype`` (default float32) and ``device`` (default the CPU): each weight is read straight
    into them, so a GPU rank never holds a full float32 copy in host RAM on the way.
    ``strict`` (default: for local folders) refuses weights that do not match the config:
    without it, transformers initialises what is missing at random and carries on.
    """
    from huggingface_hub.errors import StrictDataclassError
    from transformers import AutoModelForImageTextToText, AutoProcessor

    if not name_or_path:
        raise UserError("no model given: pass --model (a hub id or a folder, e.g. one made by `vla0 make-tiny-model`)")
    looks_local = name_or_path.startswith((".", "/", "~")) or Path(name_or_path).exists()
    if looks_local and not Path(name_or_path).expanduser().is_dir():
        raise UserError(f"model folder {name_or_path} does not exist")
    if looks_local:
        check_folder_files(Path(name_or_path).expanduser())
    strict = looks_local if strict is None else strict
    try:
        processor = AutoProcessor.from_pretrained(name_or_path)
        placed = {} if device is None else {"device_map": as_device(device)}
        vlm, info = AutoModelForImageTextToText.from_pretrained(
            name_or_path, dtype=dtype or torch.float32, output_loading_info=True, **placed
        )
    except StrictDataclassError as e:  # a config.json field of the wrong type or value
        raise UserError(f"{name_or_path}: config.json is not a valid model config: {one_line(e)}") from e
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise UserError(f"cannot load the VLM {name_or_path!r}: {one_line(e)}") from e
    except RuntimeError as e:  # transformers raises it for weights whose shapes differ from config.json
        raise UserError(f"the weights in {name_or_path} do not match its config.json (shapes differ)") from e
    if strict:
        _check_loading_info(name_or_path, info)
    if not hasattr(processor, "image_processor"):
        raise UserError(f"{name_or_path} has no image processor (transformers loaded only {type(processor).__name__})")
    return vlm, processor


class SupervisedLoss(torch.nn.Module):
    """Cross-entropy on the supervised tokens, as a module so DDP/FSDP can wrap it.

    Only supervised positions go through the vocabulary-sized output layer (most of a
    sequence is prompt and image tokens), which is where a small model spends its time.
    """

    def __init__(self, vlm):
        super().__init__()
        self.vlm = vlm
        self.fast = body_and_head(vlm) is not None
        self._no_split_modules = getattr(vlm, "_no_split_modules", None)

    def forward(self, labels: torch.Tensor, reduction: str = "mean", **batch) -> torch.Tensor:
        targets = labels[:, 1:]
        keep = targets != IGNORE
        if self.fast:
            _, body, head = body_and_head(self.vlm)  # self.vlm may have become a peft wrapper since
            hidden = body(**batch, use_cache=False).last_hidden_state[:, :-1]  # [B, L-1, Hd]
            logits = head(hidden[keep])  # [N, V]
        else:
            logits = self.vlm(**batch, use_cache=False).logits[:, :-1][keep]
        return F.cross_entropy(logits.float(), targets[keep], reduction=reduction)


def _max_positions(vlm) -> int | None:
    cfg = getattr(vlm, "config", None)
    text = cfg.get_text_config() if hasattr(cfg, "get_text_config") else cfg
    return getattr(text, "max_position_embeddings", None)


@dataclass
class Prediction:
    """One observation's chunk: what the codec made of the text, the text, what decoding cost."""

    decoded: DecodeResult
    text: str
    stats: DecodeStats


class VLA0Model:
    def __init__(self, vlm, processor, config: PolicyConfig):
        self.vlm = vlm
        self.processor = processor
        self.config = config
        self.encoder = SampleEncoder(processor, config, max_positions=_max_positions(vlm))
        self.tokenizer = self.encoder.tokenizer
        self.chat = self.encoder.chat
        self.codec: ActionCodec = self.encoder.codec
        self.loss_module = SupervisedLoss(vlm)
        self.action_tokens = ActionTokens.from_chat(self.chat)

    @classmethod
    def from_pretrained(
        cls, name_or_path: str, config: PolicyConfig, dtype=None, device=None, strict: bool | None = None
    ) -> VLA0Model:
        vlm, processor = load_vlm(name_or_path, dtype=dtype, device=device, strict=strict)
        return cls(vlm, processor, config)

    @property
    def device(self) -> torch.device:
        return next(self.vlm.parameters()).device

    def encode(self, sample: dict, train: bool = False, rng: np.random.Generator | None = None) -> dict:
        return self.encoder.encode(sample, train, rng)

    def collate(self, feats: list[dict], padding_side: str = "right") -> dict:
        return self.encoder.collate(feats, padding_side)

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
        return self.loss_module(reduction=reduction, **self._to_device(batch))

    def decode_ids(
        self,
        batch: dict,
        steps: int | None = None,
        drafts: list[list[str]] | None = None,
        use_cache: bool = True,
        max_new_tokens: int | None = None,
        on_numbers: Callable[[int, int, list[int]], None] | None = None,
        static: bool = False,
        compile: bool = False,
    ) -> tuple[list[list[int]], list[DecodeStats]]:
        """Greedy decoding of a left-padded batch under the config's constraint -> (new token ids
        per sample, ``DecodeStats`` per sample). ``steps`` < H stops after that many timesteps
        (``steps * D`` numbers); ``drafts`` (draft numbers per sample) make it speculative.
        ``static`` / ``compile``: the static-shape path (``vla0.model.decode_static``), same tokens."""
        horizon, dims = self.config.action.horizon, self.codec.action_dim
        steps = horizon if steps is None else steps
        if not 1 <= steps <= horizon:
            raise UserError(f"steps must be in 1..{horizon} (the horizon), got {steps}")
        batch = self._to_device(batch)
        batch.pop("labels", None)
        constraint = make_constraint(self.config.constraint, self.action_tokens, horizon * dims, self.codec.bins)
        max_new = max_new_tokens or self.codec.max_text_tokens(steps) + len(self.chat.end_ids)
        return decode_batch(
            self.vlm,
            batch,
            self.action_tokens,
            constraint,
            max_new=max_new,
            drafts=drafts,
            stop_numbers=steps * dims if steps < horizon else None,
            use_cache=use_cache,
            on_numbers=on_numbers,
            static=static,
            compile=compile,
        )

    def generate_ids(self, batch: dict, use_cache: bool = True, max_new_tokens: int | None = None) -> list[list[int]]:
        """Greedy, constrained generation of whole chunks for a left-padded batch -> new token ids per sample."""
        return self.decode_ids(batch, use_cache=use_cache, max_new_tokens=max_new_tokens)[0]

    def predict_chunks(
        self,
        samples: list[dict],
        steps: int | None = None,
        decode: str = "greedy",
        previous: list[tuple[str | None, int]] | None = None,
        on_steps: Callable[[int, np.ndarray], None] | None = None,
        compile: bool = False,
    ) -> list[Prediction]:
        """Observations -> one ``Prediction`` each (``steps`` timesteps, default H). Under
        ``decode="speculative"``, ``previous[i]`` = (the text of sample i's previous chunk, the
        timesteps executed since) is the draft; the output is the same as greedy's.
        ``on_steps(i, actions)`` (streaming) hears, while the batch decodes, each time sample i has
        more whole timesteps written: their actions ``[k, D]``, the first k rows of its final chunk. ``compile``:
        the decode forwards through ``torch.compile`` over a static cache (the same output)."""
        check_choice("decode", decode, DECODES)
        dims, horizon = self.codec.action_dim, self.config.action.horizon
        if not isinstance(samples, (list, tuple)) or not samples:
            what = "an empty list" if isinstance(samples, (list, tuple)) else type(samples).__name__
            raise UserError(f"predict_chunks takes a list of one or more observations, got {what}")
        if steps is not None and (not isinstance(steps, numbers.Integral) or isinstance(steps, bool)):
            raise UserError(f"steps must be a whole number in 1..{horizon} (the horizon), got {steps!r}")
        steps = horizon if steps is None else int(steps)
        drafts = None
        if decode == "speculative" and previous is not None:
            drafts = [shifted_draft(text, shift, dims, steps * dims) for text, shift in previous]
        on_numbers = None if on_steps is None else self._steps_heard(steps, on_steps)
        was_training = self.vlm.training
        self.vlm.eval()
        try:
            feats = [self.encode({**s, "actions": None}, train=False) for s in samples]
            batch = self.collate(feats, padding_side="left")
            ids, stats = self.decode_ids(batch, steps=steps, drafts=drafts, on_numbers=on_numbers, compile=compile)
        finally:
            self.vlm.train(was_training)
        texts = [self.tokenizer.decode(row, skip_special_tokens=True) for row in ids]
        return [Prediction(self.codec.decode(t, steps), t, s) for t, s in zip(texts, stats)]

    def _steps_heard(self, steps: int, on_steps: Callable[[int, np.ndarray], None]):
        """``decode``'s ``on_numbers`` -> ``on_steps(i, [k, D])`` each time row i has more whole
        timesteps (``steps`` at most): its text so far, read by the codec."""
        dims, heard = self.codec.action_dim, {}

        def on_numbers(i: int, closed: int, ids: list[int]) -> None:
            k = min(closed // dims, steps)
            if k > heard.get(i, 0):
                heard[i] = k
                on_steps(i, self.codec.whole_steps(self.tokenizer.decode(ids, skip_special_tokens=True))[:k])

        return on_numbers

    def predict(self, samples: list[dict]) -> tuple[list[DecodeResult], list[str]]:
        """Observations -> decoded action chunks ``[H, D]`` (with repair records) and raw texts."""
        out = self.predict_chunks(samples)
        return [p.decoded for p in out], [p.text for p in out]

    # -- persistence ------------------------------------------------------------------
    def save_pretrained(self, folder: str | Path) -> None:
        """Weights (safetensors), processor and vla0 config: everything the policy needs."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.vlm.save_pretrained(folder)
        self.processor.save_pretrained(folder)
        self.config.save(folder)
