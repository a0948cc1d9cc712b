"""Camera images -> the images the VLM sees. Shared by training and the policy at run time.

Training: random crop of ``crop_scale`` of each side, colour jitter (brightness, contrast,
saturation, hue, in random order), resize to ``size``. Evaluation: centre crop, no jitter.
With ``tile`` the cameras are placed side by side into one ``size x (n * size)`` image.

Random choices come from a numpy ``Generator`` that the caller passes in, so a sample's
augmentation is a pure function of its seed (resumed runs reproduce it exactly).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from PIL import Image
from torchvision.transforms.v2 import functional as F

from vla0.errors import UserError, check_finite
from vla0.keys import camera_key


@dataclass
class ImageConfig:
    cameras: list[str] = field(default_factory=lambda: ["image", "wrist_image"])  # in prompt order; [] = all
    size: int = 224  # side of each camera image fed to the model (the processor sets the multiple)
    crop_scale: float = 0.875  # crop this fraction of each side (random in training, centre at eval)
    tile: bool = True  # one image, cameras side by side (paper); False: separate images
    jitter: bool = True  # colour jitter in training
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    # [height, width] of the camera frames the policy was trained on (set from the dataset by
    # `vla0 train`); runners render at this size so evaluation sees what training saw
    camera_shape: list[int] | None = None

    def __post_init__(self):
        if isinstance(self.cameras, str):
            self.cameras = [c for c in self.cameras.split(",") if c]
        if len(set(self.cameras)) != len(self.cameras):
            raise UserError(f"cameras listed twice: {self.cameras}")
        # Which sizes a model accepts (Qwen2-VL: multiples of 28) is the processor's rule: SampleEncoder checks it.
        if not isinstance(self.size, int) or self.size < 1:
            raise UserError(f"image size must be a positive integer, got {self.size!r}")
        check_finite(self, "images.")
        if not 0 < self.crop_scale <= 1:
            raise UserError(f"crop_scale must be in (0, 1], got {self.crop_scale}")
        # the jitter draws a factor in [1 - x, 1 + x] (torchvision refuses a negative one) and a hue shift in
        # [-x, x] (torchvision: at most half the colour circle)
        for name in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, name) <= 1:
                raise UserError(
                    f"images.{name} must be in [0, 1] (the jitter's factor is drawn from [1 - x, 1 + x]), "
                    f"got {getattr(self, name)}"
                )
        if not 0 <= self.hue <= 0.5:
            raise UserError(
                f"images.hue (the jitter's hue shift, a fraction of the colour circle) must be in "
                f"[0, 0.5], got {self.hue}"
            )

    @property
    def num_images(self) -> int:
        return 1 if self.tile else len(self.cameras)

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of each image given to the processor."""
        return (self.size, self.size * len(self.cameras)) if self.tile else (self.size, self.size)


def find_camera(images: dict, name: str):
    """Look a camera up by its exact key, else by its last dotted part ("observation.images.x" -> "x")."""
    key = camera_key(name, images)
    if key is not None:
        return images[key]
    raise UserError(f"camera {name!r} not in the observation; it has {sorted(images)}")


_FLOAT_TOLERANCE = 1e-3  # float frames a little outside [0, 1] from resampling are still fine
_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def _as_tensor(img) -> torch.Tensor:
    if isinstance(img, torch.Tensor):
        return img.detach().cpu()
    if isinstance(img, Image.Image):
        return torch.from_numpy(np.asarray(img.convert("RGB")).copy())
    arr = np.asarray(img)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise ValueError(f"not an image array: {type(img).__name__} of dtype {arr.dtype}")
    if arr.dtype in (np.uint16, np.uint32, np.uint64):  # torch has no such tensors; refused below anyway
        arr = arr.astype(np.int64)
    return torch.from_numpy(np.ascontiguousarray(arr))


def _to_tensor(img, camera: str = "image") -> torch.Tensor:
    """One camera frame -> CHW uint8 tensor, or a UserError naming the camera and the problem.

    Accepted: uint8 0-255 (HWC or CHW; numpy, PIL or torch) and float in [0, 1] (HWC or CHW, as
    LeRobot gives them). A float frame holding 0-255 is refused rather than clipped: clipping
    turns it almost white.
    """
    try:
        t = _as_tensor(img)
    except (TypeError, ValueError) as e:
        raise UserError(f"camera {camera!r}: {e}") from e
    shape = tuple(t.shape)
    if t.ndim != 3:
        raise UserError(f"camera {camera!r}: an image must have 3 dimensions (HxWx3 or 3xHxW), got shape {shape}")
    if t.shape[-1] == 3:
        t = t.permute(2, 0, 1)
    elif t.shape[0] != 3:
        raise UserError(f"camera {camera!r}: an image needs 3 colour channels (HxWx3 or 3xHxW), got shape {shape}")
    if t.shape[1] == 0 or t.shape[2] == 0:
        raise UserError(f"camera {camera!r}: the image is empty (shape {shape})")
    if t.dtype == torch.uint8:
        return t.contiguous()
    if t.dtype not in _FLOAT_DTYPES:
        raise UserError(f"camera {camera!r}: images must be uint8 (0-255) or float (0-1), got {str(t.dtype).split('.')[-1]}")
    f = t.float()
    if not torch.isfinite(f).all():
        raise UserError(f"camera {camera!r}: the float image holds NaN or infinite values")
    lo, hi = f.min().item(), f.max().item()
    if lo < -_FLOAT_TOLERANCE or hi > 1 + _FLOAT_TOLERANCE:
        raise UserError(
            f"camera {camera!r}: float images must hold values in [0, 1], got {lo:g}..{hi:g} "
            "(give 0-255 images as uint8)"
        )
    return (f.clamp(0, 1) * 255).round().to(torch.uint8).contiguous()


def _jitter(t: torch.Tensor, cfg: ImageConfig, rng: np.random.Generator) -> torch.Tensor:
    ops = [
        lambda x: F.adjust_brightness(x, rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)),
        lambda x: F.adjust_contrast(x, rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)),
        lambda x: F.adjust_saturation(x, rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)),
        lambda x: F.adjust_hue(x, rng.uniform(-cfg.hue, cfg.hue)),
    ]
    for i in rng.permutation(len(ops)):
        t = ops[i](t)
    return t


def transform_camera(
    img, cfg: ImageConfig, train: bool, rng: np.random.Generator | None = None, camera: str = "image"
) -> torch.Tensor:
    """One camera frame -> ``[3, size, size]`` uint8."""
    t = _to_tensor(img, camera)
    h, w = t.shape[-2:]
    ch, cw = max(1, round(h * cfg.crop_scale)), max(1, round(w * cfg.crop_scale))
    if train:
        rng = rng or np.random.default_rng()
        top, left = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    else:
        top, left = (h - ch) // 2, (w - cw) // 2
    t = t[:, top : top + ch, left : left + cw]
    if (ch, cw) != (cfg.size, cfg.size):
        t = F.resize(t, [cfg.size, cfg.size], antialias=True)
    if train and cfg.jitter:
        t = _jitter(t, cfg, rng)
    return t


def prepare_images(images: dict, cfg: ImageConfig, train: bool, rng: np.random.Generator | None = None) -> list:
    """Named camera frames -> the list of PIL images for the prompt (one if tiled)."""
    frames = [transform_camera(find_camera(images, c), cfg, train, rng, camera=c) for c in cfg.cameras]
    if cfg.tile:
        frames = [torch.cat(frames, dim=-1)]  # side by side: [3, size, n * size]
    return [Image.fromarray(f.permute(1, 2, 0).numpy()) for f in frames]
