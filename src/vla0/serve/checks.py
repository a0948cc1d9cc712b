"""What a ``vla0 serve`` request's observation may hold, bounded by the checkpoint: its cameras (no
others), 3-channel images up to ``MAX_IMAGE_SIDE`` pixels a side, uint8 or finite floats, a state of
the trained size (at most ``MAX_STATE`` values), an instruction string (at most ``MAX_INSTRUCTION``
characters). ``check_observation`` turns either observation form into the dict the policy reads, or
raises a ``UserError`` naming the problem (the server answers it as ``{"kind": "error", ...}``).
"""

from __future__ import annotations

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.policy.observations import as_observation

MAX_IMAGE_SIDE = 1024  # pixels: a camera frame larger than this is refused (the policy resizes to ~224)
MAX_STATE = 1024  # values in obs["state"]
MAX_INSTRUCTION = 4096  # characters


def _image_problem(name: str, img) -> str | None:
    if not isinstance(img, np.ndarray):
        return f"camera {name!r}: an image must be an array, got {type(img).__name__}"
    if img.dtype not in (np.uint8, np.float32, np.float64):
        return f"camera {name!r}: images must be uint8 (0-255) or float (0-1), got {img.dtype}"
    if img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
        return f"camera {name!r}: an image must be HxWx3 or 3xHxW, got shape {list(img.shape)}"
    sides = img.shape[:2] if img.shape[-1] == 3 else img.shape[1:]
    if min(sides) < 1 or max(sides) > MAX_IMAGE_SIDE:
        return f"camera {name!r}: image sides must be 1..{MAX_IMAGE_SIDE} pixels, got shape {list(img.shape)}"
    if img.dtype != np.uint8 and not np.isfinite(img).all():
        return f"camera {name!r}: the float image holds NaN or infinite values"
    return None


def check_observation(obs, metadata: dict) -> dict:
    """A request's observation (either form) -> vla0's dict holding exactly what the policy reads."""
    if obs is None:
        raise UserError("the request has no 'obs'")
    obs = as_observation(obs)
    instruction = obs.get(INSTRUCTION)
    if not isinstance(instruction, str):
        raise UserError(f"the observation needs an {INSTRUCTION!r} string (LeRobot form: 'task')")
    if len(instruction) > MAX_INSTRUCTION:
        raise UserError(f"the instruction has {len(instruction)} characters, over the limit of {MAX_INSTRUCTION}")
    images = obs.get(IMAGES)
    if not isinstance(images, dict):
        raise UserError(f"the observation needs {IMAGES!r}: a map of camera name -> image")
    cameras, picked, keys = metadata["cameras"], {}, {}
    for name in cameras:
        key = camera_key(name, images)
        if key is None:
            raise UserError(
                f"camera {name!r} is missing; this policy reads {cameras}, the observation has {sorted(images)}"
            )
        problem = _image_problem(name, images[key])
        if problem:
            raise UserError(problem)
        picked[name], keys[name] = images[key], key
    extra = sorted(set(images) - set(keys.values()))
    if extra:
        raise UserError(f"camera(s) {extra} are not read by this policy (it reads {cameras}): leave them out")
    out = {IMAGES: picked, INSTRUCTION: instruction}
    state = obs.get(STATE)
    if state is not None:
        if state.size > MAX_STATE:
            raise UserError(f"obs['state'] has {state.size} values, over the limit of {MAX_STATE}")
        out[STATE] = state
    want = metadata.get("state_dim") if metadata.get("use_state") else None
    if want is not None and (state is None or state.size != want):
        got = "none" if state is None else f"{state.size} values"
        raise UserError(f"this policy was trained with a {want}-D state in its prompt: obs['state'] has {got}")
    return out
