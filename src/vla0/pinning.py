"""Fix a processor's resize to one exact image size, by the processor family's own rules.

VLA-0 feeds every image at the size the policy was trained on, so the number of image
tokens never changes. How that size is set, and which sizes exist at all, is the
processor's business, read from the processor itself:

  Qwen2-VL / Qwen2.5-VL / Qwen3-VL  a pixel budget (``size`` shortest/longest edge = H * W);
                                    sides are multiples of ``patch_size * merge_size``
                                    (14 * 2 = 28 for Qwen2.5-VL, 16 * 2 = 32 for Qwen3-VL)
  SmolVLM / Idefics3                every image is resized to a square ``max_image_size``;
                                    ``image_seq_len`` tokens per image; no image splitting

A processor of another family, or a size its family cannot give, is a UserError.
"""

from __future__ import annotations

import math

from vla0.errors import UserError


def _edge(size, key: str):
    """``size[key]`` of a dict or of transformers' SizeDict (which is not a dict)."""
    return size.get(key) if isinstance(size, dict) else getattr(size, key, None)


def _is_qwen_vl(ip) -> bool:
    size = getattr(ip, "size", None)
    return _edge(size, "shortest_edge") is not None and hasattr(ip, "merge_size") and hasattr(ip, "patch_size")


def _is_idefics3(processor, ip) -> bool:
    return hasattr(processor, "image_seq_len") and hasattr(ip, "max_image_size") and hasattr(ip, "do_image_splitting")


def _idefics3_cell(processor, ip) -> float | None:
    """Pixels per image-token row: native side / sqrt(image_seq_len), when that is exact."""
    native = _edge(ip.max_image_size, "longest_edge")
    k = math.isqrt(processor.image_seq_len)
    if k * k != processor.image_seq_len or native % k:
        return None
    return native // k


def pin_image_size(processor, height: int, width: int) -> None:
    """Fix the processor's resize to exactly ``height x width`` pixels, or raise a UserError."""
    ip = getattr(processor, "image_processor", None)
    name = type(processor).__name__
    if ip is None:
        raise UserError(f"{name} has no image processor: vla0 needs a vision-language processor")
    if _is_qwen_vl(ip):
        m = int(ip.patch_size) * int(ip.merge_size)
        if height % m or width % m:
            raise UserError(f"image size {height}x{width} does not fit {name}: sides must be multiples of {m} "
                            f"(patch {ip.patch_size} x merge {ip.merge_size}); set policy.images.size")  # fmt: skip
        ip.size = {"shortest_edge": height * width, "longest_edge": height * width}
        for attr in ("min_pixels", "max_pixels"):
            if hasattr(ip, attr):
                setattr(ip, attr, height * width)
        return
    if _is_idefics3(processor, ip):
        _pin_idefics3(processor, ip, name, height, width)
        return
    raise UserError(f"vla0 cannot pin the image size of {name} ({type(ip).__name__}): it knows the Qwen2-VL and "
                    "SmolVLM/Idefics3 processor families")  # fmt: skip


def _pin_idefics3(processor, ip, name: str, height: int, width: int) -> None:
    if height != width:
        raise UserError(f"{name} resizes every image to a square, so a {height}x{width} image (cameras tiled side by "
                        "side) cannot be pinned: set policy.images.tile false (one image per camera)")  # fmt: skip
    native = _edge(ip.max_image_size, "longest_edge")
    if height != native:
        cell = _idefics3_cell(processor, ip)
        if cell is None or height % cell:
            rule = f"a multiple of {cell}" if cell else f"{native} (its native size)"
            raise UserError(f"image size {height} does not fit {name}: it must be {rule}; set policy.images.size")
        processor.image_seq_len = (height // cell) ** 2  # token rows scale with the side
    ip.size = {"longest_edge": height}
    ip.max_image_size = {"longest_edge": height}
    ip.do_image_splitting = False  # one image -> one block of image_seq_len tokens, no crops
