"""What vla0 knows about each VLM family, in one table (``FAMILIES``).

The recipe itself is family-blind: the prompt and the label mask come from the processor's
chat template (``vla0.recipe.chat``). What does differ per family is written down here, once:

  images      how to fix the processor's resize to one exact image size, and which sizes exist
              (``PixelBudget``: Qwen2-VL / Qwen2.5-VL / Qwen3-VL; ``SquareImages``: SmolVLM / Idefics3)
  vision_ids  whether its chat template labels images "Picture N:" (``prompt.add_vision_id``)
  body        the attribute of the loaded model that is everything but the output layer (the
              fast loss and the decode loop run it, then only the rows of the output layer they need)
  tiny        the function that builds its tiny random model (``vla0 make-tiny-model --family``)

A family is looked up from a loaded processor (``family_of``: its class name; a processor of
an unlisted class whose image processor has a known shape gets that shape's size rule, and its
vision ids are read from its template) or from a model (``family_of_model``: ``config.model_type``).
``pin_image_size`` is the one entry the encoder calls; ``fit_to_model`` moves a preset's image
and prompt values to ones the ``--model``'s family takes (``vla0 train``). No weights are read here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vla0.errors import UserError


def _edge(size, key: str):
    """``size[key]`` of a dict or of transformers' SizeDict (which is not a dict)."""
    return size.get(key) if isinstance(size, dict) else getattr(size, key, None)


class PixelBudget:
    """Qwen2-VL / Qwen2.5-VL / Qwen3-VL: a pixel budget (``size`` shortest/longest edge = H * W);
    sides are multiples of ``patch_size * merge_size`` (14 * 2 = 28 for Qwen2.5-VL, 16 * 2 = 32
    for Qwen3-VL). Any H x W of such sides, so cameras tiled side by side are fine."""

    tiles = True

    def applies(self, processor) -> bool:
        ip = getattr(processor, "image_processor", None)
        return (
            _edge(getattr(ip, "size", None), "shortest_edge") is not None
            and hasattr(ip, "merge_size")
            and hasattr(ip, "patch_size")
        )

    def multiple(self, processor) -> int:
        ip = processor.image_processor
        return int(ip.patch_size) * int(ip.merge_size)

    def fit_size(self, processor, size: int) -> int:
        """The smallest side >= ``size`` that the processor can give."""
        m = self.multiple(processor)
        return -(-size // m) * m

    def pin(self, processor, height: int, width: int) -> None:
        ip, name = processor.image_processor, type(processor).__name__
        m = self.multiple(processor)
        if height % m or width % m:
            raise UserError(
                f"image size {height}x{width} does not fit {name}: sides must be multiples of {m} "
                f"(patch {ip.patch_size} x merge {ip.merge_size}); set policy.images.size"
            )
        ip.size = {"shortest_edge": height * width, "longest_edge": height * width}
        for attr in ("min_pixels", "max_pixels"):
            if hasattr(ip, attr):
                setattr(ip, attr, height * width)


class SquareImages:
    """SmolVLM / Idefics3: every image is resized to a square ``max_image_size``, ``image_seq_len``
    tokens per image, no image splitting. Sides: the native one, or a multiple of
    ``native / sqrt(image_seq_len)`` when that is whole (token rows scale with the side)."""

    tiles = False

    def applies(self, processor) -> bool:
        ip = getattr(processor, "image_processor", None)
        return (
            hasattr(processor, "image_seq_len") and hasattr(ip, "max_image_size") and hasattr(ip, "do_image_splitting")
        )

    def cell(self, processor) -> int | None:
        """Pixels per image-token row: native side / sqrt(image_seq_len), when that is exact."""
        native = _edge(processor.image_processor.max_image_size, "longest_edge")
        k = math.isqrt(processor.image_seq_len)
        if k * k != processor.image_seq_len or native % k:
            return None
        return native // k

    def fit_size(self, processor, size: int) -> int:
        """The smallest side >= ``size`` that the processor can give (the native one where it has no cell)."""
        cell = self.cell(processor)
        if cell is None:
            return _edge(processor.image_processor.max_image_size, "longest_edge")
        return -(-size // cell) * cell

    def pin(self, processor, height: int, width: int) -> None:
        ip, name = processor.image_processor, type(processor).__name__
        if height != width:
            raise UserError(
                f"{name} resizes every image to a square, so a {height}x{width} image (cameras tiled side "
                "by side) cannot be pinned: set policy.images.tile false (one image per camera)"
            )
        native = _edge(ip.max_image_size, "longest_edge")
        if height != native:
            cell = self.cell(processor)
            if cell is None or height % cell:
                rule = f"a multiple of {cell}" if cell else f"{native} (its native size)"
                raise UserError(f"image size {height} does not fit {name}: it must be {rule}; set policy.images.size")
            processor.image_seq_len = (height // cell) ** 2  # token rows scale with the side
        ip.size = {"longest_edge": height}
        ip.max_image_size = {"longest_edge": height}
        ip.do_image_splitting = False  # one image -> one block of image_seq_len tokens, no crops


PIXEL_BUDGET, SQUARE_IMAGES = PixelBudget(), SquareImages()
SIZE_RULES = (PIXEL_BUDGET, SQUARE_IMAGES)


@dataclass(frozen=True)
class Family:
    name: str  # vla0's name: `vla0 make-tiny-model --family NAME`
    title: str  # for people
    model_types: tuple[str, ...]  # transformers' config.model_type values of the family
    processor_classes: tuple[str, ...]  # transformers' processor class names of the family
    images: PixelBudget | SquareImages  # the image size rule
    vision_ids: bool | None  # its template knows "Picture N:" labels; None: look for add_vision_id in the template
    body: str = "model"  # the model's attribute that is everything but the output layer
    tiny: str | None = None  # "module:function" building its tiny random model from a TinyModelConfig

    def has_vision_ids(self, processor) -> bool:
        if self.vision_ids is not None:
            return self.vision_ids
        tokenizer = getattr(processor, "tokenizer", processor)
        template = getattr(processor, "chat_template", None) or getattr(tokenizer, "chat_template", None) or ""
        return "add_vision_id" in str(template)


FAMILIES = (
    Family("qwen2_5_vl", "Qwen2.5-VL", ("qwen2_5_vl", "qwen2_vl"), ("Qwen2_5_VLProcessor", "Qwen2VLProcessor"),
           PIXEL_BUDGET, vision_ids=True, tiny="vla0.testing.tiny:build_tiny_qwen2_5_vl"),
    Family("qwen3_vl", "Qwen3-VL", ("qwen3_vl", "qwen3_vl_moe"), ("Qwen3VLProcessor",), PIXEL_BUDGET,
           vision_ids=True, tiny="vla0.testing.tiny_qwen3_vl:build_tiny"),
    Family("smolvlm", "SmolVLM2", ("smolvlm", "idefics3"), ("SmolVLMProcessor", "Idefics3Processor"), SQUARE_IMAGES,
           vision_ids=False, tiny="vla0.testing.tiny_smolvlm:build_tiny"),
)  # fmt: skip


def family_named(name: str) -> Family:
    for family in FAMILIES:
        if family.name == name:
            return family
    raise UserError(f"unknown model family {name!r}; known: {', '.join(f.name for f in FAMILIES)}")


def family_of(processor) -> Family | None:
    """The family of a loaded processor: by its class, else by the shape of its image processor
    (an unlisted family with a known size rule, its vision ids read from its template); None if neither."""
    name = type(processor).__name__
    for family in FAMILIES:
        if name in family.processor_classes and family.images.applies(processor):
            return family
    for rule in SIZE_RULES:
        if rule.applies(processor):
            return Family(f"unlisted ({name})", name, (), (name,), rule, vision_ids=None)
    return None


def family_of_model(vlm) -> Family | None:
    """The family of a loaded model (a peft wrapper unwrapped), by ``config.model_type``."""
    core = unwrap(vlm)
    model_type = getattr(getattr(core, "config", None), "model_type", None)
    return next((f for f in FAMILIES if model_type in f.model_types), None)


def unwrap(vlm):
    """The transformers model inside a peft wrapper (its LoRA layers sit inside its modules)."""
    return vlm.get_base_model() if hasattr(vlm, "get_base_model") else vlm


def body_and_head(vlm):
    """(the transformers model, its body: everything but the output layer, the output layer) of a
    VLM, a peft wrapper unwrapped; None when the model has no such split (run the whole model)."""
    core = unwrap(vlm)
    family = family_of_model(core)
    body = getattr(core, family.body if family else "model", None)
    head = core.get_output_embeddings()
    if body is None or head is None:
        return None
    return core, body, head


def pin_image_size(processor, height: int, width: int) -> None:
    """Fix the processor's resize to exactly ``height x width`` pixels, by its family's rule, or raise a UserError."""
    ip = getattr(processor, "image_processor", None)
    name = type(processor).__name__
    if ip is None:
        raise UserError(f"{name} has no image processor: vla0 needs a vision-language processor")
    family = family_of(processor)
    if family is None:
        raise UserError(
            f"vla0 cannot pin the image size of {name} ({type(ip).__name__}): it knows the Qwen2-VL and "
            "SmolVLM/Idefics3 processor families"
        )
    family.images.pin(processor, height, width)


def fitting_values(processor, tile: bool, size: int, add_vision_id: bool | None) -> dict[str, object]:
    """The image and prompt values that must change for the processor's family to take them:
    {config field: value}, empty when they fit (or the family is unknown)."""
    family = family_of(processor)
    if family is None:
        return {}
    changes: dict[str, object] = {}
    if tile and not family.images.tiles:
        changes["policy.images.tile"] = False
    fitted = family.images.fit_size(processor, size)
    if fitted != size:
        changes["policy.images.size"] = fitted
    if add_vision_id and not family.has_vision_ids(processor):
        changes["policy.prompt.add_vision_id"] = False
    return changes


def read_processor(model: str):
    """The processor of a model (a folder, or a hub id as transformers finds it), without its
    weights; None when it cannot be read here (no such folder, a hub id offline): loading the
    model then says why."""
    from pathlib import Path

    if not model or (model.startswith((".", "/", "~")) and not Path(model).expanduser().is_dir()):
        return None
    try:
        from transformers import AutoProcessor

        return AutoProcessor.from_pretrained(model)
    except Exception:  # whatever transformers raises for a folder or id it cannot read: the model load reports it
        return None


def fit_to_model(policy, model: str, keep: set[str]) -> tuple[Family | None, dict[str, object]]:
    """Set the values of a policy config (a ``vla0.config.PolicyConfig``, e.g. a preset's) that the
    family of ``model`` cannot take to the nearest ones it can (``fitting_values``), except the
    fields named in ``keep`` (those the user set: they stay, and the encoder checks them)
    -> (the family, {config field: the value set}); (None, {}) when the processor cannot be read."""
    processor = read_processor(model)
    if processor is None:
        return None, {}
    changes = fitting_values(processor, policy.images.tile, policy.images.size, policy.prompt.add_vision_id)
    changes = {k: v for k, v in changes.items() if k not in keep}
    for path, value in changes.items():
        section, leaf = path.split(".")[1:]
        setattr(getattr(policy, section), leaf, value)
    return family_of(processor), changes
