"""LeRobot batches -> vla0 observation dicts, one per sample. A thin adapter, no recipe.

A LeRobot batch holds ``observation.image`` / ``observation.images.<cam>`` as float CHW
tensors in [0, 1] (``[B, 3, H, W]``), ``observation.state`` (``[B, S]``), ``action``
(``[B, H, D]`` in training) and ``task`` (a list of B strings, or one string). Each sample
is cut out of the batch in LeRobot's flat form and handed to vla0's own converter
(``vla0.policy.observations.as_observation``), which names the cameras (``observation.images.x``
-> ``x``) and checks the state; vla0's image code takes float CHW frames in [0, 1] as they are.
"""

from __future__ import annotations

import numpy as np
import torch
from lerobot.utils.constants import ACTION, OBS_STATE

from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.policy.observations import LEROBOT_TASK, as_observation


def batch_size(batch: dict, camera_keys: list[str]) -> int:
    missing = [k for k in camera_keys if k not in batch]
    if missing:
        have = sorted(k for k in batch if isinstance(k, str) and k.startswith("observation.image"))
        hint = f'{{"{have[0]}": "{missing[0]}"}}' if have else ""
        raise ValueError(f"the policy's camera {missing[0]!r} is not in the observation (it has {have})"
                       + (f"; map it with --rename_map='{hint}'" if hint else ""))  # fmt: skip
    return int(batch[camera_keys[0]].shape[0])


def to_observations(batch: dict, camera_keys: list[str], with_state: bool) -> list[dict]:
    """The batch's samples as vla0 observation dicts (images stay CPU tensors)."""
    n = batch_size(batch, camera_keys)
    tasks = batch.get(LEROBOT_TASK, "")
    tasks = [tasks] * n if isinstance(tasks, str) else list(tasks)
    if len(tasks) != n:
        raise ValueError(f"the batch has {n} samples but {len(tasks)} task strings")
    states = None
    if with_state:
        if OBS_STATE not in batch:
            raise ValueError(f"this policy writes the state into its prompt: {OBS_STATE!r} is missing")
        states = batch[OBS_STATE].detach().to("cpu", torch.float64).reshape(n, -1).numpy()
    out = []
    for i in range(n):
        flat = {key: batch[key][i].detach().cpu() for key in camera_keys}
        flat[LEROBOT_TASK] = str(tasks[i])
        if states is not None:
            flat[OBS_STATE] = states[i]
        out.append(as_observation(flat))
    return out


def target_actions(batch: dict) -> np.ndarray:
    """``action [B, H, D]`` -> float64 numpy (past an episode's end LeRobot repeats the last action)."""
    actions = batch[ACTION].detach().to("cpu", torch.float64)
    return actions.reshape(actions.shape[0], -1, actions.shape[-1]).numpy()


def to_wire(obs: dict) -> dict:
    """An observation for ``vla0.serve.client.PolicyClient``: numpy only, images HWC uint8 (as vla0 rounds them)."""
    images = {}
    for cam, frame in obs[IMAGES].items():
        t = frame if isinstance(frame, torch.Tensor) else torch.as_tensor(np.asarray(frame))
        if t.is_floating_point():
            t = (t.float().clamp(0, 1) * 255).round().to(torch.uint8)
        images[cam] = np.ascontiguousarray(t.permute(1, 2, 0).numpy() if t.shape[0] == 3 else t.numpy())
    wire = {IMAGES: images, INSTRUCTION: obs[INSTRUCTION]}
    if STATE in obs:
        wire[STATE] = np.asarray(obs[STATE], np.float64)
    return wire
