"""vla0 as a vla-eval model server (``vla0.integrations.vla_eval``, ``vla0 serve --protocol vla-eval``).

On vla-eval's own LIBERO benchmark, run in this process on the real simulator (1 task, 1 episode, 3
steps), with a checkpoint from ``vla0 import-authors`` (LIBERO's cameras): the observations that
reach the policy must equal, pixel for pixel, what ``vla0 eval libero`` gives it on the same task and
init state, and the state must come in the LIBERO data's form (robosuite's axis-angle), which
vla-eval's own does not. The rotation conversion is checked against robosuite's ``quat2axisangle``;
batching across connections, episode streams and the one-line errors without a simulator.
"""

import logging
import re
import signal
import subprocess
import sys
import urllib.request
from types import SimpleNamespace

import anyio
import numpy as np
import pytest
import vla_eval
from test_import_authors import make_release
from vla_eval.api import serve_background
from vla_eval.connection import Connection
from vla_eval.rotation import quat_to_axisangle

from vla0.cli import main
from vla0.errors import UserError
from vla0.importers import authors
from vla0.integrations.vla_eval import (
    VLA0ModelServer,
    camera_sources,
    libero_state,
    parse_camera_map,
    robosuite_axis_angle,
)
from vla0.recipe.images import prepare_images

LIBERO = "vla_eval.benchmarks.libero.benchmark:LIBEROBenchmark"
STEPS = 3


def libero_config(**params) -> dict:
    """vla-eval's LIBERO benchmark, libero_spatial task 0, init state 0, STEPS policy steps."""
    return {"benchmarks": [{"benchmark": LIBERO, "params": {"suite": "libero_spatial", "seed": 7, "max_steps": STEPS,
                                                            **params},
                            "episodes_per_task": 1, "max_tasks": 1}]}  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(tiny_model_dir, tmp_path_factory):
    """``vla0 import-authors`` of a release built from the tiny model (cameras image, wrist_image; v1 ensembling)."""
    root = tmp_path_factory.mktemp("vlaeval")
    make_release(root / "release", tiny_model_dir)
    authors.import_release(str(root / "release"), root / "ckpt")
    return root / "ckpt"


@pytest.fixture(scope="module")
def policy(checkpoint):
    from vla0.policy.local import Policy

    return Policy.from_pretrained(checkpoint, device="cpu")


def recording(policy, monkeypatch) -> list:
    """(observation, chunk) of every row ``policy.predict_chunks`` is given from now on (both harnesses call it)."""
    seen, call = [], type(policy).predict_chunks

    def predict_chunks(observations, **kwargs):
        chunks = call(policy, observations, **kwargs)
        seen.extend(zip(observations, chunks))
        return chunks

    monkeypatch.setattr(policy, "predict_chunks", predict_chunks, raising=False)
    return seen


# ---------------------------------------------------------------- the state's rotation


def quaternions() -> np.ndarray:  # [N, 4] x, y, z, w; x > 0 as LIBERO's Panda end effector keeps it
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:, 0] = np.abs(q[:, 0])
    near = [[1.0, 0.01, -0.03, w] for w in (-1e-3, -1e-5, -1e-7, 0.0, 1e-7, 1e-5, 1e-3)]  # gripper down: w ~ 0
    near = np.asarray(near) / np.linalg.norm(near, axis=1, keepdims=True)
    return np.concatenate([q, near])


def test_the_rotation_comes_back_in_robosuites_form():
    from robosuite.utils.transform_utils import quat2axisangle  # LIBERO's datasets were written with it

    qs = quaternions()
    assert (qs[:, 3] < 0).sum() > 50 and (qs[:, 3] > 0).sum() > 50
    flipped = 0
    for q in qs:
        robosuite = quat2axisangle(q.copy())
        canonical = quat_to_axisangle(q.astype(np.float32))  # what vla-eval's LIBERO sends (float32)
        flipped += not np.allclose(canonical, robosuite, atol=1e-3)
        assert np.allclose(robosuite_axis_angle(canonical), robosuite, atol=1e-5), q
        assert np.allclose(robosuite_axis_angle(quat_to_axisangle(q)), robosuite, atol=1e-9), q  # float64: exact
        assert np.allclose(robosuite_axis_angle(robosuite), robosuite, atol=1e-9), q  # robosuite's form stays
    assert flipped == (qs[:, 3] < 0).sum()  # vla-eval's differs exactly where w < 0
    assert np.array_equal(robosuite_axis_angle(np.zeros(3)), np.zeros(3))


def test_libero_state_converts_only_the_rotation():
    # libero_spatial task 0, init state 0, after the settle steps: vla-eval's state and vla0's
    vla_eval_state = [-0.2112, -0.0111, 1.1742, -3.13983727, 0.00284686, 0.08770975, 0.0387, -0.0387]
    out = libero_state(vla_eval_state)
    assert np.array_equal(out[[0, 1, 2, 6, 7]], np.asarray(vla_eval_state)[[0, 1, 2, 6, 7]])
    assert np.allclose(out[3:6], [3.1409, -0.0028, -0.0877], atol=1e-4)
    with pytest.raises(UserError, match="a LIBERO state has 8 values"):
        libero_state(np.zeros(7))
    with pytest.raises(UserError, match="NaN"):
        libero_state([np.nan] * 8)


# ---------------------------------------------------------------- cameras and one-line errors


def test_camera_map():
    assert camera_sources(["image", "wrist_image"], parse_camera_map(None)) == {"image": "agentview",
                                                                                "wrist_image": "wrist"}  # fmt: skip
    assert camera_sources(["observation.images.image", "image2"], parse_camera_map(None)) == {
        "observation.images.image": "agentview", "image2": "wrist"}  # fmt: skip
    assert parse_camera_map("agentview=image, wrist=wrist_image,wrist=image2") == {
        "agentview": ("image",), "wrist": ("wrist_image", "image2")}  # fmt: skip
    assert parse_camera_map({"front": "image"}) == {"front": ("image",)}
    for bad, line in [("agentview", "takes vla-eval's camera=the checkpoint's camera"), ("=image", "takes"),
                      ("a=image,b=image", "fills camera 'image' twice")]:  # fmt: skip
        with pytest.raises(UserError, match=line):
            parse_camera_map(bad)
    with pytest.raises(UserError, match=r"reads camera\(s\) \['wrist_image'\], which the camera map"):
        camera_sources(["image", "wrist_image"], parse_camera_map("agentview=image"))


def fake_obs(rng, cameras=("agentview", "wrist"), state=True) -> dict:
    obs = {"images": {k: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for k in cameras},
           "task_description": "put the bowl on the plate"}  # fmt: skip
    if state:
        obs["states"] = rng.normal(size=8)
    return obs


async def episode(url: str, observations: list, results: list, started=None, go=None) -> None:
    """One vla-eval episode over its own protocol (vla-eval's client): the actions or the error per step."""
    conn = Connection(url)
    await conn.connect()
    await conn.start_episode({"task": {"name": "t"}})
    if started is not None:
        started.release()
    if go is not None:
        await go.wait()
    for obs in observations:
        try:
            results.append(np.asarray((await conn.act(obs))["actions"]))
        except RuntimeError as e:
            results.append(str(e))
    await conn.end_episode({})
    await conn.close()


async def concurrent_episodes(url: str, observations: list, results: list) -> None:
    """One episode per list of observations, all connected before any sends its first one."""
    started, go = anyio.Semaphore(0), anyio.Event()
    async with anyio.create_task_group() as tg:
        for obs, out in zip(observations, results):
            tg.start_soon(episode, url, obs, out, started, go)
        for _ in observations:
            await started.acquire()
        go.set()


def test_episodes_are_streams_batched_across_connections(policy):
    """Two concurrent episodes share model calls (batch 2) and each gets the actions it gets alone."""
    rng = np.random.default_rng(0)
    obs = [[fake_obs(rng) for _ in range(2)] for _ in range(2)]
    alone = []
    for i in range(2):
        server = VLA0ModelServer(policy, max_batch_size=1)
        with serve_background(server) as handle:
            out = []
            anyio.run(episode, handle.url, obs[i], out)
        alone.append(out)
        assert server.batch_sizes == {1: 2} and not server.streams  # one call per step; the stream dropped at the end
    server = VLA0ModelServer(policy, max_batch_size=2, max_wait_time=0.5)
    together = [[], []]
    with serve_background(server) as handle:
        anyio.run(concurrent_episodes, handle.url, obs, together)
    assert server.batch_sizes.get(2, 0) >= 1, server.batch_sizes
    for a, b in zip(alone, together):
        assert all(x.shape == (7,) and x[-1] in (-1.0, 1.0) for x in b)  # LIBERO's action, the gripper snapped
        np.testing.assert_allclose(np.stack(a), np.stack(b), atol=1e-5)


def test_the_server_logs_its_batch_sizes(policy, caplog):
    """Every log_every model calls one INFO line counts the calls so far by batch size (here: every call)."""
    rng = np.random.default_rng(2)
    obs = [[fake_obs(rng) for _ in range(2)] for _ in range(2)]
    server = VLA0ModelServer(policy, max_batch_size=2, max_wait_time=0.5, log_every=1)
    with caplog.at_level(logging.INFO, logger="vla0.vla_eval"), serve_background(server) as handle:
        anyio.run(concurrent_episodes, handle.url, obs, [[], []])
    lines = [r.getMessage() for r in caplog.records if "model calls by batch size" in r.getMessage()]
    calls = sum(server.batch_sizes.values())
    assert server.batch_sizes.get(2, 0) >= 1 and len(lines) == calls, (server.batch_sizes, lines)
    sizes = ", ".join(f"{k}={v}" for k, v in sorted(server.batch_sizes.items()))
    assert lines[-1] == f"{calls} model calls by batch size: {sizes} (max batch 2)"
    with pytest.raises(UserError, match="log_every must be a number of model calls >= 0"):
        VLA0ModelServer(policy, log_every=-1)


def test_a_camera_the_benchmark_does_not_send_is_one_line(policy, caplog):
    server = VLA0ModelServer(policy)
    assert server.get_observation_params() == {"send_wrist_image": True}
    rng = np.random.default_rng(1)
    out = []
    with caplog.at_level(logging.ERROR, logger="vla_eval"), serve_background(server) as handle:
        anyio.run(episode, handle.url, [fake_obs(rng, cameras=("agentview",))], out)
    assert isinstance(out[0], str) and "this checkpoint reads cameras ['image', 'wrist_image']" in out[0]
    assert "['wrist'] missing" in out[0]
    logged = [r for r in caplog.records if "Error in on_observation" in r.getMessage()]
    assert logged and all(r.exc_info is None and "['wrist'] missing" in r.getMessage() for r in logged)


def test_a_state_checkpoint_asks_for_the_state_and_refuses_none(policy):
    # the policy's interface as a checkpoint trained with LIBERO's 8-D state shows it (no model call here)
    state_policy = SimpleNamespace(cameras=policy.cameras, ensembler=policy.ensembler,
                                   metadata={**policy.metadata, "use_state": True, "state_dim": 8})  # fmt: skip
    server = VLA0ModelServer(state_policy)
    assert server.get_observation_params() == {"send_wrist_image": True, "send_state": True}
    assert server.get_observation_spec()["state"].format == "eef_pos3_axisangle3_gripper2"
    with pytest.raises(UserError, match="trained with a 8-D state in its prompt: the benchmark sent none"):
        server.observation(fake_obs(np.random.default_rng(0), state=False))


# ---------------------------------------------------------------- on vla-eval's LIBERO, real simulator


@pytest.mark.slow  # two LIBERO episodes (~25 s each)
def test_the_policy_sees_what_vla0_eval_libero_gives_it(policy, tmp_path, caplog, monkeypatch):
    from vla0.sim import libero as sim

    ours = recording(policy, monkeypatch)
    sim.run(policy, ["libero_spatial"], tasks=[0], episodes=1, out_dir=tmp_path / "vla0", max_steps=STEPS,
            progress=False)  # fmt: skip
    theirs = recording(policy, monkeypatch)
    with caplog.at_level(logging.INFO, logger="vla_eval"):
        results = vla_eval.evaluate(VLA0ModelServer(policy), libero_config(send_state=True), docker=False,
                                    no_save=True)  # fmt: skip
    assert results[0]["num_errors"] == 0 and results[0]["tasks"][0]["episodes"][0]["steps"] == STEPS
    assert any("Spec validation passed" in r.getMessage() for r in caplog.records)  # vla-eval's own cross-check
    assert len(ours) == len(theirs) == STEPS  # v1 ensembling, execute_steps 1: a model call every step
    cfg = policy.config.images
    for (a, _), (b, _) in zip(ours, theirs):
        assert a["instruction"] == b["instruction"]
        for camera in policy.cameras:
            assert a["images"][camera].dtype == b["images"][camera].dtype == np.uint8
            assert np.array_equal(a["images"][camera], b["images"][camera]), camera
        assert all(np.array_equal(np.asarray(x), np.asarray(y))
                   for x, y in zip(prepare_images(a["images"], cfg, False), prepare_images(b["images"], cfg, False)))  # fmt: skip
        np.testing.assert_allclose(b["state"], a["state"], atol=1e-6)
    assert ours[0][0]["state"][3] > 3 and theirs[0][0]["state"][3] > 3  # vla-eval itself sent -3.1398 (w < 0 there)
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(ours, theirs))  # the same inputs, the same chunks


@pytest.mark.slow  # a `vla0 serve` process (~10 s) and one LIBERO episode (~25 s)
def test_vla0_serve_protocol_vla_eval_runs_an_episode(checkpoint):
    cmd = [sys.executable, "-m", "vla0.cli", "serve", "--policy", str(checkpoint), "--protocol", "vla-eval",
           "--port", "0", "--device", "cpu"]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        for line in proc.stderr:
            found = re.search(r"to vla-eval on (ws://127\.0\.0\.1:(\d+)) \(max batch 8", line)
            if found:
                break
        else:
            pytest.fail(f"vla0 serve exited with {proc.wait()}")
        url, port = found.group(1), found.group(2)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=10) as health:  # the readiness probe
            assert health.status == 200 and b'"ok"' in health.read()
        results = vla_eval.run(libero_config(), server_url=url, docker=False, no_save=True)
        assert results[0]["num_errors"] == 0 and results[0]["tasks"][0]["episodes"][0]["steps"] == STEPS
        info = results[0]["server_info"]
        assert info["model_server"] == "VLA0ModelServer" and info["observation_params"] == {"send_wrist_image": True}
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
        assert proc.returncode == 130 and "vla0 serve: interrupted" in rest
        assert "EPISODE_END" in rest and "Traceback" not in rest
    finally:
        proc.kill()
        proc.wait()


SERVE_ERRORS = [
    (["--token", "x"], "--token: only with --protocol vla0"),
    (["--max-pending", "3"], "--max-pending: only with --protocol vla0"),
    (["--host", "0.0.0.0"], "refusing to listen on 0.0.0.0 with --protocol vla-eval"),
    (["--camera-map", "agentview"], "--camera-map takes vla-eval's camera=the checkpoint's camera"),
    (["--max-batch", "0"], "--max-batch must be >= 1"),
    (["--state-form", "canonical"], "--state-form must be one of robosuite, as-sent; got 'canonical'"),
    (["--state-form", ""], "--state-form must be one of robosuite, as-sent; got ''"),
]  # fmt: skip


@pytest.mark.parametrize("flags, message", SERVE_ERRORS, ids=[" ".join(f) for f, _ in SERVE_ERRORS])
def test_serve_vla_eval_refuses_bad_flags_in_one_line(checkpoint, capsys, flags, message):
    assert main(["serve", "--policy", str(checkpoint), "--protocol", "vla-eval", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vla0 serve: error: ") and message in err and "\n" not in err, err


def test_camera_map_is_refused_with_vla0s_protocol(checkpoint, capsys):
    assert main(["serve", "--policy", str(checkpoint), "--camera-map", "agentview=image"]) == 2
    assert "--camera-map is for --protocol vla-eval" in capsys.readouterr().err
    assert main(["serve", "--policy", str(checkpoint), "--state-form", "as-sent"]) == 2
    assert "--state-form is for --protocol vla-eval" in capsys.readouterr().err


@pytest.mark.parametrize("flags, form", [([], "robosuite"), (["--state-form", "as-sent"], "as-sent")])
def test_serve_vla_eval_passes_the_state_form_to_the_server(checkpoint, monkeypatch, flags, form):
    from vla0.integrations import vla_eval as integration

    served = []
    monkeypatch.setattr(integration, "serve", lambda server, host, port, name: served.append(server))
    assert main(["serve", "--policy", str(checkpoint), "--protocol", "vla-eval", "--device", "cpu", *flags]) == 0
    assert served[0].state_form == form
    state = np.array([0.1, 0.2, 0.3, -3.1398, 0.0, 0.0, 0.04, -0.04])  # vla-eval's rotation: robosuite's differs
    seen = served[0].observation(fake_obs(np.random.default_rng(0)) | {"states": state})["state"]
    np.testing.assert_array_equal(seen, libero_state(state) if form == "robosuite" else state)
    assert not np.array_equal(libero_state(state), state)


def test_action_spec_and_gripper(policy):
    from vla_eval.specs import GRIPPER_CLOSE_01, POSITION_DELTA, ROTATION_EULER

    libero = VLA0ModelServer(policy)
    assert {k: v.format for k, v in libero.get_action_spec().items()} == {
        "position": "delta_xyz", "rotation": "axis_angle", "gripper": "binary_close_positive"}  # fmt: skip
    a = np.array([0.1, -0.2, 0.3, 0.01, 0.02, 0.03, 0.0])
    assert libero.action(a).tolist() == pytest.approx([0.1, -0.2, 0.3, 0.01, 0.02, 0.03, -1.0])  # 0: open, as vla0
    assert libero.action(a + np.eye(7)[6] * 0.2)[-1] == 1.0
    other = VLA0ModelServer(policy, action_spec={"position": POSITION_DELTA, "rotation": ROTATION_EULER,
                                                 "gripper": GRIPPER_CLOSE_01})  # fmt: skip
    assert other.get_action_spec()["rotation"].format == "euler_xyz" and other.action(a)[-1] == 0.0  # not binary
    with pytest.raises(UserError, match="the action spec has 4 dimensions, this checkpoint writes 7"):
        VLA0ModelServer(policy, action_spec={"position": POSITION_DELTA, "gripper": GRIPPER_CLOSE_01})
    with pytest.raises(UserError, match="state_form must be one of robosuite, as-sent"):
        VLA0ModelServer(policy, state_form="canonical")


def test_from_pretrained_takes_the_checkpoint_and_the_server_settings(checkpoint):
    server = VLA0ModelServer.from_pretrained(checkpoint, device="cpu", camera_map="front=image,wrist=wrist_image",
                                             max_batch_size=2)  # fmt: skip
    assert server.sources == {"image": "front", "wrist_image": "wrist"} and server.max_batch_size == 2
    assert server.ensemble.mode == "v1" and server.ensemble.execute_steps == 1  # the imported checkpoint's
    assert set(server.get_observation_spec()) == {"front", "wrist", "language"}
    with pytest.raises(UserError, match="max_batch_size must be >= 1"):
        VLA0ModelServer(server.policy, max_batch_size=0)
