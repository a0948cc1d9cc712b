"""A vla0 checkpoint as a model server of allenai's vla-eval (``pip install "vla0[vla-eval]"``).

    from vla0.integrations.vla_eval import VLA0ModelServer
    import vla_eval
    vla_eval.evaluate(VLA0ModelServer.from_pretrained("runs/x/checkpoints/last"), "libero.yaml", docker=False)

or, from the shell, ``vla0 serve --policy CKPT --protocol vla-eval`` and then ``vla-eval run
--config libero.yaml --no-docker`` (``docs/vla-eval.md``).

What it does: each vla-eval episode is one vla0 episode stream (``vla0.policy.stream.EpisodeStream``:
the checkpoint's ensembling and ``execute_steps``, its previous chunk drafting the next one),
started at vla-eval's episode start and dropped at its end; the streams that need a chunk at
once share one model call (``refill``; vla-eval's ``predict_batch``, up to ``max_batch_size``).
vla-eval's observation is mapped onto the checkpoint's: its images by a camera map (LIBERO's
``agentview`` -> ``image``, ``wrist`` -> ``wrist_image`` / ``image2`` by default), its
``task_description`` as the instruction, its ``states`` with the rotation turned back into the
form LIBERO's datasets hold (``robosuite_axis_angle``). The model server tells the benchmark
what to send (``get_observation_params``) and declares its specs for vla-eval's cross-check.

What it does not know: the simulator (the benchmark runs in vla-eval), and any benchmark's state
other than LIBERO's 8-D ``[eef pos 3, eef axis-angle 3, gripper joints 2]``. This is the only
module of vla0 that imports ``vla_eval``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
from vla_eval.model_servers.predict import PredictModelServer
from vla_eval.specs import (
    GRIPPER_CLOSE_POS,
    IMAGE_RGB,
    LANGUAGE,
    POSITION_DELTA,
    ROTATION_AA,
    STATE_EEF_POS_AA_GRIP,
    DimSpec,
)

from vla0.errors import UserError, check_choice
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.policy.observations import check_state
from vla0.policy.stream import EpisodeStream, refill
from vla0.sim.libero import ACTION_DIM as LIBERO_ACTION_DIM
from vla0.sim.libero import snap_gripper

log = logging.getLogger("vla0.vla_eval")

# vla-eval's image key -> the vla0 cameras it fills (LIBERO's names: vla0.sim.libero.CAMERAS)
DEFAULT_CAMERA_MAP = {"agentview": ("image",), "wrist": ("wrist_image", "image2")}
WRIST_PARAM = {"wrist": "send_wrist_image"}  # vla-eval's LIBERO benchmarks send this camera only when asked
STATE_FORMS = ("robosuite", "as-sent")
LIBERO_ACTION_SPEC = {"position": POSITION_DELTA, "rotation": ROTATION_AA, "gripper": GRIPPER_CLOSE_POS}
BINARY_GRIPPERS = ("binary_close_positive", "binary_close_negative")  # sent as -1 / +1 (vla0.sim.libero.snap_gripper)
LIBERO_STATE_DIM = 8  # eef position 3, eef axis-angle 3, gripper joints 2


# ---------------------------------------------------------------- the state's rotation


def robosuite_axis_angle(axis_angle) -> np.ndarray:  # [3] -> [3]
    """An axis-angle rotation -> the one robosuite's ``quat2axisangle`` gives for it, which LIBERO's
    datasets hold (and ``vla0 eval libero`` sends).

    One rotation has two quaternions, q and -q; robosuite turns the one MuJoCo reports into
    ``u * t`` with t in [0, 2 pi) (t > pi when w < 0), while vla-eval first flips q to w >= 0 and
    so gives ``u * t`` with t in [0, pi]: ``-u * (2 pi - t)`` of the same rotation when MuJoCo's w
    was negative. At LIBERO's gripper-down pose w is near 0, so vla-eval's rotation can flip sign
    from step to step while robosuite's is continuous. The lost sign is restored from the x
    component: the Panda's end-effector quaternion in LIBERO keeps x > 0 over its workspace (the
    gripper points down, x near 1; a yaw of less than pi either way keeps it positive). Either form
    of the rotation comes out in robosuite's, so a state sent with vla-eval's ``quat_no_antipodal``
    passes unchanged."""
    aa = np.asarray(axis_angle, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(aa))
    if angle < 1e-12:
        return np.zeros(3)
    quat = np.concatenate([aa / angle * math.sin(angle / 2), [math.cos(angle / 2)]])  # x, y, z, w
    if quat[0] < 0:
        quat = -quat
    # robosuite.utils.transform_utils.quat2axisangle, as LIBERO's data were written with it
    w = min(max(float(quat[3]), -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return quat[:3] * 2.0 * math.acos(w) / den


def libero_state(state) -> np.ndarray:  # [8] -> [8]
    """vla-eval's LIBERO state -> the LeRobot LIBERO data's: the rotation in robosuite's form."""
    state = check_state(state).copy()
    if state.shape != (LIBERO_STATE_DIM,):
        raise UserError(
            f"a LIBERO state has {LIBERO_STATE_DIM} values (eef position, eef axis-angle, gripper "
            f"joints), the benchmark sent {state.size}: give state_form='as-sent' for another"
        )
    state[3:6] = robosuite_axis_angle(state[3:6])
    return state


# ---------------------------------------------------------------- cameras


def parse_camera_map(text: str | dict | None) -> dict[str, tuple[str, ...]]:
    """``"agentview=image,wrist=wrist_image"`` (vla-eval's image key = the checkpoint's camera; a key
    may fill several cameras) or a dict of the same -> {vla-eval key: (vla0 cameras)}. None: LIBERO's."""
    if text is None:
        return dict(DEFAULT_CAMERA_MAP)
    if isinstance(text, dict):
        pairs = [(k, c) for k, v in text.items() for c in ((v,) if isinstance(v, str) else v)]
    else:
        pairs = []
        for item in str(text).split(","):
            key, eq, camera = item.strip().partition("=")
            if not eq or not key.strip() or not camera.strip():
                raise UserError(
                    f"--camera-map takes vla-eval's camera=the checkpoint's camera, comma-separated "
                    f"(agentview=image,wrist=wrist_image), got {item.strip()!r}"
                )
            pairs.append((key.strip(), camera.strip()))
    out: dict[str, tuple[str, ...]] = {}
    for key, camera in pairs:
        if not isinstance(key, str) or not isinstance(camera, str) or not key or not camera:
            raise UserError(f"a camera map names cameras by strings, got {key!r}={camera!r}")
        if any(camera in cams for cams in out.values()):
            raise UserError(f"the camera map fills camera {camera!r} twice")
        out[key] = out.get(key, ()) + (camera,)
    if not out:
        raise UserError("the camera map is empty")
    return out


def camera_sources(cameras: list[str], camera_map: dict[str, tuple[str, ...]]) -> dict[str, str]:
    """The checkpoint's camera -> the vla-eval image key that fills it; a camera the map does not fill
    is one line (a checkpoint camera named ``observation.images.x`` matches ``x``)."""
    sources, missing = {}, []
    for camera in cameras:
        keys = [k for k, cams in camera_map.items() if camera_key(camera, cams) is not None]
        if keys:
            sources[camera] = keys[0]
        else:
            missing.append(camera)
    if missing:
        named = ", ".join(f"{k}={c}" for k, cams in camera_map.items() for c in cams)
        raise UserError(
            f"this checkpoint reads camera(s) {missing}, which the camera map ({named}) does not fill "
            "from vla-eval's images: give --camera-map VLA_EVAL_CAMERA=CHECKPOINT_CAMERA,..."
        )
    return sources


# ---------------------------------------------------------------- the model server


class VLA0ModelServer(PredictModelServer):
    """A vla0 policy (``vla0.policy.local.Policy``, or anything with its ``predict_chunks``, ``act_steps``,
    ``ensembler``, ``cameras``, ``metadata``) as a vla-eval model server.

    ``camera_map``: vla-eval image key -> checkpoint camera(s), a dict or ``"agentview=image,..."``
    (default LIBERO's). ``state_form``: ``robosuite`` turns vla-eval's LIBERO state into the LIBERO
    data's form (``libero_state``), ``as-sent`` passes ``states`` through. ``action_spec``: what the
    checkpoint's actions are, for vla-eval's cross-check ({component: ``vla_eval.specs.DimSpec``};
    default LIBERO's for a 7-D checkpoint, none otherwise); a binary gripper (the last dimension) is
    sent snapped to -1 / +1 by its sign, as ``vla0 eval libero`` steps it. ``max_batch_size``: the
    observations of concurrent episodes (vla-eval shards) decoded in one model call. ``log_every``: every
    that many model calls, one INFO line on the ``vla0.vla_eval`` logger counts the calls so far by their
    batch size (``100 model calls by batch size: 1=12, 2=88 (max batch 8)``); 0: never.

    vla-eval's own ``chunk_size`` / ``action_ensemble`` (``PredictModelServer``'s) are left unset: every
    observation reaches ``predict_batch``, which returns one action (``[D]``, so vla-eval buffers no
    chunk), and the checkpoint's ensembling and ``execute_steps`` run in the episode's stream."""

    def __init__(
        self,
        policy,
        *,
        camera_map=None,
        state_form: str = "robosuite",
        action_spec: dict | None = None,
        max_batch_size: int = 8,
        max_wait_time: float = 0.01,
        log_every: int = 100,
    ):
        check_choice("state_form", state_form, STATE_FORMS)
        if isinstance(max_batch_size, bool) or not isinstance(max_batch_size, int) or max_batch_size < 1:
            raise UserError(f"max_batch_size must be >= 1, got {max_batch_size!r}")
        if isinstance(log_every, bool) or not isinstance(log_every, int) or log_every < 0:
            raise UserError(f"log_every must be a number of model calls >= 0 (0: never), got {log_every!r}")
        super().__init__(max_batch_size=max_batch_size, max_wait_time=max_wait_time)
        self.policy, self.state_form = policy, state_form
        self.camera_map = parse_camera_map(camera_map)
        self.sources = camera_sources(list(policy.cameras), self.camera_map)
        meta = policy.metadata
        self.state_dim = meta.get("state_dim") if meta.get("use_state") else None
        self.action_dim = meta["action_dim"]
        if action_spec is None:
            action_spec = dict(LIBERO_ACTION_SPEC) if self.action_dim == LIBERO_ACTION_DIM else {}
        if sum(spec.dims for spec in action_spec.values()) not in (0, self.action_dim):
            raise UserError(
                f"the action spec has {sum(s.dims for s in action_spec.values())} dimensions, this "
                f"checkpoint writes {self.action_dim}"
            )
        self.action_spec = action_spec
        gripper = action_spec.get("gripper")
        self.snap_gripper = gripper is not None and gripper.format in BINARY_GRIPPERS and gripper.dims == 1
        self.ensemble = policy.ensembler.config
        self.streams: dict[tuple[str, str], EpisodeStream] = {}  # (session, episode) -> its stream
        self.batch_sizes: dict[int, int] = {}  # model calls by their batch size
        self.log_every = log_every
        _one_line_user_errors()

    @classmethod
    def from_pretrained(
        cls,
        folder: str | Path,
        *,
        ensemble=None,
        device=None,
        dtype=None,
        decode: str = "greedy",
        constraint: str | None = None,
        **kwargs,
    ) -> VLA0ModelServer:
        """A checkpoint folder (``Policy.from_pretrained``'s arguments) as a model server (``__init__``'s)."""
        from vla0.policy.local import Policy  # the model stack

        policy = Policy.from_pretrained(
            folder, ensemble=ensemble, device=device, dtype=dtype, decode=decode, constraint=constraint
        )
        return cls(policy, **kwargs)

    # -- what the benchmark is asked for and told
    def get_observation_params(self) -> dict:
        params = {WRIST_PARAM[k]: True for k in set(self.sources.values()) if k in WRIST_PARAM}
        if self.state_dim is not None:
            params["send_state"] = True
        return params

    def get_observation_spec(self) -> dict[str, DimSpec]:
        spec = {key: IMAGE_RGB for key in self.sources.values()}
        spec["language"] = LANGUAGE
        if self.state_dim is not None:
            spec["state"] = STATE_EEF_POS_AA_GRIP if self.state_form == "robosuite" else DimSpec("state", 0, "raw")
        return spec

    def get_action_spec(self) -> dict[str, DimSpec]:
        return dict(self.action_spec)  # empty: vla-eval's cross-check has nothing to compare

    # -- vla-eval's observation -> vla0's
    def observation(self, obs: dict) -> dict:
        """vla-eval's observation -> the dict the policy reads (``vla0.keys``), or one line saying what is missing."""
        images = obs.get("images")
        if not isinstance(images, dict):
            raise UserError("the benchmark sent no 'images': this vla0 checkpoint reads images")
        missing = sorted({k for k in self.sources.values() if k not in images})
        if missing:
            hint = "; vla-eval's LIBERO sends 'wrist' with send_wrist_image" if "wrist" in missing else ""
            raise UserError(
                f"this checkpoint reads cameras {list(self.sources)} from vla-eval's "
                f"{sorted(set(self.sources.values()))}, the benchmark sent {sorted(images)}: "
                f"{missing} missing (--camera-map maps other names){hint}"
            )
        instruction = obs.get("task_description")
        if not isinstance(instruction, str):
            raise UserError("the benchmark sent no 'task_description' string: vla0 needs the instruction")
        out = {IMAGES: {camera: images[key] for camera, key in self.sources.items()}, INSTRUCTION: instruction}
        state = obs.get("states")
        if state is not None:
            out[STATE] = libero_state(state) if self.state_form == "robosuite" else check_state(state)
        if self.state_dim is not None and (state is None or out[STATE].size != self.state_dim):
            got = "none (vla-eval's LIBERO: send_state)" if state is None else f"{out[STATE].size} values"
            raise UserError(
                f"this checkpoint was trained with a {self.state_dim}-D state in its prompt: the benchmark sent {got}"
            )
        return out

    # -- vla-eval's callbacks
    async def on_episode_start(self, config: dict, ctx) -> None:
        await super().on_episode_start(config, ctx)
        self.streams[(ctx.session_id, ctx.episode_id)] = EpisodeStream(self.ensemble)

    async def on_episode_end(self, result: dict, ctx) -> None:
        await super().on_episode_end(result, ctx)
        self.streams.pop((ctx.session_id, ctx.episode_id), None)

    async def on_observation(self, obs: dict, ctx) -> None:
        # checked here, per connection, so that one episode's bad observation fails no other in its batch
        await super().on_observation(self.observation(obs), ctx)

    def predict_batch(self, obs_batch: list[dict], ctx_batch: list) -> list[dict]:
        """In vla-eval's inference thread: one model call for the episodes that need a chunk, then
        every episode's action (its own ensembling)."""
        streams = [
            self.streams.setdefault((c.session_id, c.episode_id), EpisodeStream(self.ensemble)) for c in ctx_batch
        ]
        refilled = refill(self.policy, streams, obs_batch)
        if refilled:
            self.batch_sizes[len(refilled)] = self.batch_sizes.get(len(refilled), 0) + 1
            calls = sum(self.batch_sizes.values())
            if self.log_every and calls % self.log_every == 0:
                log.info(
                    "%d model calls by batch size: %s (max batch %d)",
                    calls,
                    ", ".join(f"{k}={v}" for k, v in sorted(self.batch_sizes.items())),
                    self.max_batch_size,
                )
        return [{"actions": self.action(stream.act(obs))} for stream, obs in zip(streams, obs_batch)]

    def action(self, action) -> np.ndarray:
        """A binary gripper leaves snapped to -1 / +1, as ``vla0 eval libero`` steps LIBERO."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        return (snap_gripper(action) if self.snap_gripper else action).astype(np.float32)


def serve(server: VLA0ModelServer, host: str = "127.0.0.1", port: int = 8000, name: str = "vla0") -> None:
    """vla-eval's websocket server (its protocol, ``GET /health``) until interrupted; logs the address bound."""
    import anyio
    from vla_eval.model_servers.serve import serve_async

    async def main():
        async with anyio.create_task_group() as tg:
            bound = await tg.start(serve_async, server, host, port)
            url = f"ws://[{host}]:{bound}" if ":" in host else f"ws://{host}:{bound}"
            log.info(
                "serving %s to vla-eval on %s (max batch %d; cameras %s)",
                name,
                url,
                server.max_batch_size,
                ", ".join(f"{k}->{c}" for c, k in server.sources.items()),
            )

    anyio.run(main)


class _UserErrorLine(logging.Filter):
    """vla-eval logs a failed callback with its traceback; a UserError (the input's fault) is one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], UserError):
            record.msg, record.args = f"{record.getMessage()}: {record.exc_info[1]}", ()
            record.exc_info = record.exc_text = None
        return True


def _one_line_user_errors() -> None:
    logger = logging.getLogger("vla_eval.model_servers.serve")
    if not any(isinstance(f, _UserErrorLine) for f in logger.filters):
        logger.addFilter(_UserErrorLine())
