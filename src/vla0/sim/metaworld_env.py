"""Meta-World v3's environment as vla0 sees it: the tasks and their instructions, the cameras,
``MetaWorldEnv(task, seed)`` (one episode's env: upright camera images, state, success).

Observations follow ``vla0.keys``; ``obs[STATE]`` is proprioception only (hand xyz and
gripper opening, the first 4 numbers of Meta-World's vector), because the full vector
holds object and goal positions that a vision policy must not be given. The full vector is
passed as ``obs[RAW_OBS]`` for the scripted expert. metaworld and mujoco are imported inside
functions, so importing this module is cheap.
"""

from __future__ import annotations

import atexit
import os
import sys
from collections.abc import Sequence

import numpy as np

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE

FPS = 80  # Meta-World's control rate
ACTION_DIM = 4  # dx, dy, dz (hand), gripper effort (-1 open .. 1 close)
STATE_DIM = 4  # hand xyz, gripper opening
FULL_STATE_DIM = 39  # Meta-World's whole observation: hand, gripper, objects, goal (privileged)
RAW_OBS = "metaworld_obs"  # extra obs key: Meta-World's full 39-D vector
DEFAULT_CAMERAS = ("corner", "gripperPOV")
DEFAULT_IMAGE_SIZE = 224
MIN_IMAGE_SIZE = 16  # rendered frames smaller than this hold too little to learn from or to evaluate on

INSTRUCTIONS = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "move the puck from one bin to the other bin",
    "box-close-v3": "pick up the lid and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "reach over the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "reach around the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "open the drawer",
    "faucet-close-v3": "turn the faucet clockwise to close it",
    "faucet-open-v3": "turn the faucet counter-clockwise to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach over the wall to the goal position",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grab the stick and pull the box with it",
    "stick-push-v3": "grab the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "slide the window closed",
    "window-open-v3": "slide the window open",
}


def check_tasks(tasks: str | Sequence[str]) -> list[str]:
    """Task names from a list or a comma-separated string; UserError for unknown ones."""
    if isinstance(tasks, str):
        tasks = [t.strip() for t in tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in INSTRUCTIONS]
    if unknown:
        raise UserError(f"unknown Meta-World task(s) {', '.join(unknown)}; valid: {', '.join(INSTRUCTIONS)}")
    if not tasks:
        raise UserError("no Meta-World task given")
    twice = sorted({t for t in tasks if tasks.count(t) > 1})
    if twice:  # its episodes would replay the same seeds and count twice
        raise UserError(f"Meta-World task(s) {', '.join(twice)} given twice: name each task once")
    return list(tasks)


def check_image_size(size: int, flag: str = "--image-size") -> int:
    """A rendered image side of at least ``MIN_IMAGE_SIZE`` pixels (MuJoCo's renderer fails on a
    size of 0 or less, deep in EGL); ``size`` itself."""
    if not isinstance(size, int) or isinstance(size, bool) or size < MIN_IMAGE_SIZE:
        raise UserError(f"{flag} must be a whole number of pixels >= {MIN_IMAGE_SIZE}, got {size}")
    return size


def camera_names(cameras: str | Sequence[str] | None) -> tuple[str, ...]:
    """Camera names from a list or comma string; accepts dataset keys (observation.images.X)."""
    if cameras is None:
        return ()
    if isinstance(cameras, str):
        cameras = cameras.split(",")
    return tuple(c.strip().removeprefix("observation.images.") for c in cameras if c.strip())


class _Renderer:
    """What ``mujoco.Renderer`` draws (an offscreen RGB image of a named camera), with its GL and
    MuJoCo render contexts made once per process, task and image size instead of once per
    episode: making them takes ~0.6 s (textures, meshes and fonts uploaded) against ~14 ms a
    frame. Every episode of a task is built from the same model file, so the uploaded assets
    are the same; the scene is the episode's own. Freed at exit (an EGL context left to the
    garbage collector errors at interpreter exit)."""

    _contexts: dict = {}  # (task, size) -> (GLContext, MjrContext)

    def __init__(self, model, task: str, size: int):
        import mujoco

        key = (task, size)
        if key not in self._contexts:
            model.vis.quality.offsamples = 0  # no MSAA; read when the render context is made
            model.vis.global_.offwidth = model.vis.global_.offheight = size  # a buffer of the image's size
            gl = mujoco.GLContext(size, size)
            gl.make_current()
            context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, context)
            if not self._contexts:
                atexit.register(_Renderer.free_all)
            self._contexts[key] = (gl, context)
        self.gl, self.context = self._contexts[key]
        self.model, self.size = model, size
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.option = mujoco.MjvOption()
        self.rect = mujoco.MjrRect(0, 0, size, size)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED

    def render(self, data, camera: str) -> np.ndarray:
        """[size, size, 3] uint8 of the named camera."""
        import mujoco

        self.camera.fixedcamid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        mujoco.mjv_updateScene(
            self.model, data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL.value, self.scene
        )
        self.gl.make_current()
        mujoco.mjr_render(self.rect, self.scene, self.context)
        out = np.empty((self.size, self.size, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(out, None, self.rect, self.context)
        return out[::-1]

    @classmethod
    def free_all(cls) -> None:
        for gl, context in cls._contexts.values():
            try:
                gl.make_current()
                context.free()
                gl.free()
            except Exception:  # the EGL display is gone already (robosuite's exit handler, in a process
                # that also ran LIBERO, terminates it first) and its contexts with it: nothing to free,
                # and nothing for the context's __del__ to report at exit
                if hasattr(gl, "_context"):
                    gl._context = None
        cls._contexts.clear()


class MetaWorldEnv:
    """One episode of one task, built fresh from its seed (see the module docstring).

    Renders through ``_Renderer`` (MSAA, shadows and reflections off: several times faster
    than gym's ``render()``; its GL contexts are kept per process and task). Cameras whose up
    axis points below the horizon (``corner``, ``corner2``..``4`` in Meta-World's model) are
    turned 180 degrees so that every image comes upright.
    """

    def __init__(self, task: str, seed: int, *, image_size: int = DEFAULT_IMAGE_SIZE,
                 cameras: Sequence[str] = DEFAULT_CAMERAS, full_state: bool = False):
        if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            os.environ.setdefault("MUJOCO_GL", "egl")  # read at mujoco's import; its default (glfw) needs X
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        check_tasks([task])
        self.task, self.seed, self.instruction = task, int(seed), INSTRUCTIONS[task]
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=self.seed)
        model = self.env.model
        self.cameras = tuple(cameras)
        known = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        missing = [c for c in self.cameras if c not in known]
        if missing:
            raise UserError(f"unknown Meta-World camera(s) {', '.join(missing)}; valid: {', '.join(known)}")
        self.renderer = _Renderer(model, task, image_size) if self.cameras else None
        self._raw = None
        self._rotate: dict[str, bool] = {}
        self.state_dim = FULL_STATE_DIM if full_state else STATE_DIM  # obs["state"]: all 39 (goal included) or proprioception
        # Meta-World's own task distance (reach: hand to goal; push: puck to goal), the
        # closest this episode came: how near a failed episode got
        self.min_target_distance: float | None = None

    def reset(self) -> dict:
        raw, _ = self.env.reset()
        # decided once per episode, so a tracking camera never flips mid-episode
        self._rotate = {c: self.env.data.cam(c).xmat.reshape(3, 3)[2, 1] < 0 for c in self.cameras}
        self._raw = raw
        self.min_target_distance = None
        return self._obs()

    def step(self, action, render: bool = True) -> tuple[dict, bool]:
        """Execute one action; return (observation, success). ``render`` False: the observation
        has no images (rendering is most of a step's time; it changes nothing in the simulation)."""
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Meta-World actions have {ACTION_DIM} numbers, got shape {action.shape}")
        self._raw, _, _, _, info = self.env.step(action)
        if "obj_to_target" in info:
            d = float(info["obj_to_target"])
            self.min_target_distance = d if self.min_target_distance is None else min(d, self.min_target_distance)
        return self._obs(render), bool(info["success"])

    def render(self) -> dict[str, np.ndarray]:
        images = {}
        for cam in self.cameras:
            image = self.renderer.render(self.env.data, cam)  # [S, S, 3] uint8
            images[cam] = np.ascontiguousarray(image[::-1, ::-1] if self._rotate[cam] else image)
        return images

    def _obs(self, render: bool = True) -> dict:
        return {
            IMAGES: self.render() if render else {},
            INSTRUCTION: self.instruction,
            STATE: self._raw[: self.state_dim].astype(np.float32),
            RAW_OBS: self._raw.copy(),  # float64, as the experts were written for
        }

    def close(self) -> None:
        self.renderer = None  # its contexts stay for the next episode of the task (``_Renderer``)
        self.env.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
