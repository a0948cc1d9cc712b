"""Which device and floating-point type a model runs in: training's ``auto`` mixed precision and
``Policy.from_pretrained``'s default dtype.

bf16 only where the GPU computes it natively (Ampere and newer). Older GPUs (V100, T4) only emulate
it, slowly. There training's ``auto`` takes fp16 mixed precision (float32 master weights, a loss
scaler) and says so; inference, which has neither, runs in float32 unless fp16 is asked for:
Qwen2.5-VL's activations overflow fp16's range. The CPU gets float32. This module knows devices
and dtypes, not models.
"""

from __future__ import annotations

import os
import sys

import torch

from vla0.errors import UserError

PRECISION_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "no": torch.float32}  # Accelerate's names
_said: set[str] = set()  # messages already printed by this process


def as_device(device: str | torch.device | None = None, flag: str = "device") -> torch.device:
    """``device`` as a ``torch.device`` (a string or one already); ``None``: the GPU if there is one.
    A device this machine lacks is one line naming it (``flag``: how the caller spells the setting), the
    same for every command and for ``Policy.from_pretrained``, before any weight is placed on it."""
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise UserError(f"{flag} {device!r} is not a torch device (cpu, cuda, cuda:1, mps, ...)") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"{flag} {device}: no CUDA GPU is available here (give {flag} cpu)")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise UserError(f"{flag} {device}: this machine has {count} CUDA GPU(s), cuda:0..cuda:{count - 1}")
    if parsed.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"{flag} {device}: MPS is not available here (give {flag} cpu)")
    return parsed


def auto_precision(device: str | torch.device | None = None) -> str:
    """``"bf16"``, ``"fp16"`` or ``"no"`` (float32) for ``device``: bf16 on a GPU that has it natively,
    fp16 on older GPUs (said once), float32 elsewhere."""
    device = as_device(device)
    if device.type != "cuda":
        return "no"
    # including_emulation=False: the default also answers True on GPUs that only emulate bf16
    if torch.cuda.is_bf16_supported(including_emulation=False):
        return "bf16"
    _say_once(
        f"this GPU ({_gpu_name()}) has no native bf16: running in fp16 (pass a dtype or "
        "--train.mixed-precision to choose another)"
    )
    return "fp16"


def auto_dtype(device: str | torch.device | None = None) -> torch.dtype:
    """The dtype inference runs in on ``device`` by default: bf16 on a GPU that has it natively, float32
    elsewhere (older GPUs included, said once: fp16 weights overflow there with no loss scaler to
    notice; pass ``dtype=torch.float16`` to take that risk)."""
    device = as_device(device)
    if device.type != "cuda":
        return torch.float32
    if torch.cuda.is_bf16_supported(including_emulation=False):
        return torch.bfloat16
    _say_once(
        f"this GPU ({_gpu_name()}) has no native bf16: the policy runs in float32 (fp16 overflows in Qwen2.5-VL; "
        "Policy.from_pretrained(..., dtype=torch.float16) to choose it anyway)"
    )
    return torch.float32


def precision_dtype(precision: str) -> torch.dtype:
    """Accelerate's mixed-precision name (bf16, fp16, no) -> the dtype the model computes in."""
    return PRECISION_DTYPES[precision]


def _gpu_name() -> str:
    try:
        return torch.cuda.get_device_name()
    except (RuntimeError, AssertionError):
        return "cuda"


def _say_once(message: str) -> None:
    """Once per process, and only on the first rank of a multi-process launch (not once per GPU)."""
    if message not in _said:
        _said.add(message)
        if os.environ.get("RANK", "0") == "0":
            print(message, file=sys.stderr)


def check_device(device: str | None) -> None:
    """--device names a torch device this machine has (before the weights are loaded)."""
    as_device(device, "--device")
