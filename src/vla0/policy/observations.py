"""Observation forms -> the one dict every vla0 policy reads (``vla0.keys``). Numpy only.

Two forms are accepted, locally (``Policy.act`` / ``predict_chunk``) and over the wire
(``vla0 serve``), and both come out as the documented dict:

- vla0's own: ``{"images": {camera: HxWx3 uint8}, "instruction": str, "state": [S]}``;
- LeRobot's flat form: ``observation.images.<camera>`` (or ``observation.image`` for a single
  camera, named ``image``), HWC uint8 or CHW float in [0, 1]; ``observation.state``; ``task``.

Image values are passed through unchanged (``vla0.recipe.images`` accepts HWC/CHW, uint8/float);
the state must be numbers and finite, here, so that a NaN from a sensor is refused
rather than written into the prompt.
"""

from __future__ import annotations

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE

LEROBOT_IMAGES = "observation.images."  # + camera name
LEROBOT_IMAGE = "observation.image"  # LeRobot's single-camera key; the camera is called "image"
LEROBOT_STATE = "observation.state"
LEROBOT_TASK = "task"


def is_lerobot(obs: dict) -> bool:
    return any(isinstance(k, str) and (k == LEROBOT_IMAGE or k.startswith(LEROBOT_IMAGES)) for k in obs)


def as_observation(obs) -> dict:
    """Either accepted form -> vla0's dict (a new dict; other keys are kept as they are)."""
    if not isinstance(obs, dict):
        raise UserError(f"an observation must be a dict, got {type(obs).__name__}")
    if is_lerobot(obs):
        if IMAGES in obs:
            raise UserError(f"the observation mixes vla0's {IMAGES!r} with LeRobot's observation.image* keys")
        out = {
            k: v
            for k, v in obs.items()
            if not (k == LEROBOT_IMAGE or k.startswith(LEROBOT_IMAGES) or k in (LEROBOT_STATE, LEROBOT_TASK))
        }
        out[IMAGES] = {
            ("image" if k == LEROBOT_IMAGE else k.removeprefix(LEROBOT_IMAGES)): v
            for k, v in obs.items()
            if k == LEROBOT_IMAGE or k.startswith(LEROBOT_IMAGES)
        }
        if LEROBOT_TASK in obs:
            out[INSTRUCTION] = obs[LEROBOT_TASK]
        if LEROBOT_STATE in obs:
            out[STATE] = obs[LEROBOT_STATE]
        obs = out
    else:
        obs = dict(obs)
    if obs.get(STATE) is not None:
        obs[STATE] = check_state(obs[STATE])
    return obs


def check_state(state) -> np.ndarray:
    """A state vector (``[S]`` or ``[1, S]``) as float64 ``[S]``, or a UserError (not numbers, NaN or infinite)."""
    try:
        arr = np.asarray(state)
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise TypeError(f"dtype {arr.dtype}")
        arr = arr.astype(np.float64).reshape(-1) if arr.ndim <= 1 or arr.shape[:1] == (1,) and arr.ndim == 2 else None
    except (TypeError, ValueError) as e:
        raise UserError(f"obs[{STATE!r}] must be a vector of numbers: {e}") from None
    if arr is None:
        raise UserError(f"obs[{STATE!r}] must be a vector, got shape {np.shape(state)}")
    if not np.isfinite(arr).all():
        raise UserError(f"obs[{STATE!r}] holds NaN or infinite values")
    return arr
