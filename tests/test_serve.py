"""``vla0 serve``: the server side. A real model (the tiny one, overfit for a second so its
actions depend on the observation) behind a real websocket server on an ephemeral port.

Bad requests are a table (request -> the error the client reads); fuzzing sends 1,000 more
and then checks the server still serves a good client; 16 concurrent clients must be
batched and still get exactly the local policy's actions."""

import json
import logging
import re
import signal
import subprocess
import sys
import threading
import urllib.request

import msgpack
import numpy as np
import pytest
from conftest import random_sample
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vla0.cli import main
from vla0.errors import UserError
from vla0.policy.local import Policy
from vla0.serve.client import PolicyClient, ServerError, ServerUnavailable
from vla0.serve.server import MAX_IMAGE_SIDE, PolicyServer, ServerThread
from vla0.serve.wire import pack, unpack


@pytest.fixture(scope="module")
def server(checkpoint):
    srv = PolicyServer(Policy.from_pretrained(checkpoint, device="cpu"), max_batch=16, extra={"policy_digest": "d1"})
    with ServerThread(srv) as thread:
        yield thread


def observations(n, seed=0):
    rng = np.random.default_rng(seed)
    obs = [random_sample(rng, with_actions=False) for _ in range(n)]
    for o in obs[1::2]:
        o["instruction"] = "open the top drawer"
    return obs


def raw_connection(url):
    ws = connect(url, compression=None, proxy=None, max_size=None, legacy=True)
    assert unpack(ws.recv(timeout=10))["kind"] == "metadata"
    return ws


def arr(a):
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def good_obs():
    return observations(1)[0]


def act_with(**changes):
    obs = good_obs()
    images = {k: arr(v) for k, v in obs["images"].items()}
    obs = {"images": images, "instruction": obs["instruction"]}
    for key, value in changes.items():  # "image.<camera>" replaces a camera; None removes
        where, key = (images, key.split(".", 1)[1]) if key.startswith("image.") else (obs, key)
        if value is None:
            where.pop(key)
        else:
            where[key] = value
    return msgpack.packb({"kind": "act", "obs": obs, "id": 1})


BIG = MAX_IMAGE_SIDE + 1
BAD_REQUESTS = [
    ("garbage bytes", b"\xc1\xff\x00garbage", "not a msgpack message"),
    ("a text frame", "hello", "text frames are not vla0 messages"),
    ("not a map", msgpack.packb([1, 2, 3]), "a message must be a msgpack map, got list"),
    ("no kind", msgpack.packb({"obs": {}}), "a message needs a string 'kind'"),
    ("unknown kind", msgpack.packb({"kind": "fly"}), "unknown message kind 'fly'"),
    ("no obs", msgpack.packb({"kind": "act"}), "the request has no 'obs'"),
    ("obs a list", msgpack.packb({"kind": "act", "obs": [1]}), "an observation must be a dict, got list"),
    ("missing camera", act_with(**{"image.wrist_image": None}), "camera 'wrist_image' is missing"),
    ("extra camera", act_with(**{"image.top": arr(np.zeros((8, 8, 3), np.uint8))}), "camera(s) ['top'] are not read"),
    ("2-D image", act_with(**{"image.image": arr(np.zeros((8, 8), np.uint8))}), "an image must be HxWx3 or 3xHxW, got shape [8, 8]"),
    ("4 channels", act_with(**{"image.image": arr(np.zeros((8, 8, 4), np.uint8))}), "got shape [8, 8, 4]"),
    ("int64 image", act_with(**{"image.image": arr(np.zeros((8, 8, 3), np.int64))}), "images must be uint8 (0-255) or float (0-1), got int64"),
    ("float16 dtype", act_with(**{"image.image": {"dtype": "float16", "shape": [1], "data": b"\0\0"}}), "dtype 'float16' is not allowed"),
    ("object dtype", act_with(**{"image.image": {"dtype": "object", "shape": [1], "data": b"\0" * 8}}), "dtype 'object' is not allowed"),
    ("data short of shape", act_with(**{"image.image": {"dtype": "uint8", "shape": [8, 8, 3], "data": b"\0" * 10}}), "needs 192 bytes of data, got 10"),
    ("negative dim", act_with(**{"image.image": {"dtype": "uint8", "shape": [-1, 8, 3], "data": b""}}), "non-negative integers"),
    ("huge declared shape", act_with(**{"image.image": {"dtype": "uint8", "shape": [10**6, 10**6, 3], "data": b""}}), "over the limit of"),
    ("oversized image", act_with(**{"image.image": arr(np.zeros((BIG, 8, 3), np.uint8))}), f"image sides must be 1..{MAX_IMAGE_SIDE} pixels"),
    ("NaN float image", act_with(**{"image.image": arr(np.full((8, 8, 3), np.nan, np.float32))}), "the float image holds NaN"),
    ("float image 0-255", act_with(**{"image.image": arr(np.full((8, 8, 3), 200, np.float32))}), "float images must hold values in [0, 1]"),
    ("NaN state", act_with(state=arr(np.array([0.1, np.nan]))), "obs['state'] holds NaN or infinite values"),
    ("state a string", act_with(state="up"), "obs['state'] must be a vector of numbers"),
    ("no instruction", act_with(instruction=None), "the observation needs an 'instruction' string"),
    ("instruction a number", act_with(instruction=3), "the observation needs an 'instruction' string"),
    ("images a list", act_with(images=[1]), "the observation needs 'images'"),
    ("id a string", msgpack.packb({"kind": "reset", "id": "x"}), "'id' must be an integer"),
    ("steps past the horizon", pack({"kind": "predict_chunk", "obs": good_obs(), "steps": 3}), "'steps' must be an integer in 1..2"),
    ("nested too deep", msgpack.packb({"kind": "act", "obs": [[[[[[[[[[1]]]]]]]]]]}), "nested more than 8 levels"),
    ("int map key", msgpack.packb({"kind": "act", 1: 2}), "not a msgpack message"),
    ("ext type", msgpack.packb({"kind": "act", "obs": msgpack.ExtType(5, b"x")}), "not a msgpack message"),
]  # fmt: skip


@pytest.mark.parametrize("raw, message", [(r, m) for _, r, m in BAD_REQUESTS], ids=[n for n, _, _ in BAD_REQUESTS])
def test_a_bad_request_gets_one_error_line_and_the_connection_stays_usable(server, raw, message):
    ws = raw_connection(server.url)
    try:
        ws.send(raw)
        reply = unpack(ws.recv(timeout=30))
        assert reply["kind"] == "error" and message in reply["error"], reply
        assert "\n" not in reply["error"]
        ws.send(pack({"kind": "act", "obs": good_obs(), "id": 7}))  # the same connection still acts
        ok = unpack(ws.recv(timeout=30))
        assert ok["kind"] == "act" and ok["id"] == 7 and ok["action"].shape == (3,)
    finally:
        ws.close()


def test_served_actions_equal_the_local_policy_and_metadata_says_what_it_serves(server, local, checkpoint):
    client = PolicyClient(server.url)
    meta = client.metadata
    assert (meta["schema"], meta["horizon"], meta["action_dim"], meta["cameras"]) == (1, 2, 3, ["image", "wrist_image"])
    assert meta["image_size"] == 56 and meta["use_instruction"] and not meta["use_state"]
    assert meta["model"] == local.config.model and meta["policy_digest"] == "d1" and meta["max_batch"] == 16
    assert {k: meta[k] for k in local.metadata} == local.metadata
    # where the served weights live: an evaluation through this server records them in its folder
    from vla0.sim.identity import policy_identity

    assert (meta["device"], meta["dtype"]) == ("cpu", "float32")
    assert {k: policy_identity(client)[k] for k in ("device", "dtype")} == {"device": "cpu", "dtype": "float32"}
    obs = observations(6)
    local.reset()
    client.reset()
    for o in obs:  # act: ensembling on the server, per connection
        a, b = local.act(o), client.act(o)
        assert b.dtype == np.float64 and np.array_equal(a, b)
    chunks = [local.predict_chunk(o) for o in obs]
    assert len({c.tobytes() for c in chunks}) > 1  # the actions do depend on the observation
    for o, c in zip(obs, chunks):
        assert np.array_equal(client.predict_chunk(o), c)
    assert client.chunks == 12 and client.failed_calls == 0
    client.close()


def test_one_step_decoding_over_the_wire_equals_local(checkpoint, local, server):
    """Without ensembling an act needs one timestep: the server generates only that, as Policy.act does."""
    obs = observations(4, seed=3)
    one_step = local.with_ensemble(mode="none", execute_steps=1)
    assert one_step.act_steps() == 1
    with PolicyClient(server.url) as client:
        assert np.array_equal(client.predict_chunk(obs[0], steps=1), local.predict_chunk(obs[0], steps=1))
        assert client.predict_chunk(obs[0], steps=1).shape == (1, 3)
    srv = PolicyServer(Policy.from_pretrained(checkpoint, device="cpu").with_ensemble(mode="none", execute_steps=1))
    with ServerThread(srv) as thread, PolicyClient(thread.url) as client:
        one_step.reset()
        client.reset()
        assert all(np.array_equal(one_step.act(o), client.act(o)) for o in obs)


def test_lerobot_flat_observations_locally_and_over_the_wire(server, local):
    obs = good_obs()
    flat = {f"observation.images.{k}": v.transpose(2, 0, 1).astype(np.float32) / 255 for k, v in obs["images"].items()}
    flat["task"] = obs["instruction"]
    flat["observation.images.top"] = np.zeros((8, 8, 3), np.uint8)  # a camera the policy does not read
    want = local.predict_chunk(obs)
    assert np.array_equal(local.predict_chunk(flat), want)  # CHW float in [0, 1], LeRobot's names
    with PolicyClient(server.url) as client:
        assert np.array_equal(client.predict_chunk(flat), want)  # the client leaves 'top' out


def test_sixteen_concurrent_clients_are_batched_and_each_gets_the_local_actions(server, local):
    n, steps = 16, 2  # two acts per stream: the second ensembles with its own stream's first chunk
    streams = [observations(steps, seed=100 + i) for i in range(n)]
    expected = []
    for stream in streams:
        local.reset()
        expected.append([local.act(o) for o in stream])
    before = sum(k * v for k, v in server.server.batcher.batch_sizes.items())
    clients = [PolicyClient(server.url) for _ in range(n)]
    got, errors, barrier = [None] * n, [], threading.Barrier(n)

    def run(i):
        try:
            clients[i].reset()
            barrier.wait()
            got[i] = [clients[i].act(o) for o in streams[i]]
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors
    for g, e in zip(got, expected):
        assert all(np.array_equal(a, b) for a, b in zip(g, e))
    sizes = server.server.batcher.batch_sizes
    assert max(sizes) > 1  # requests that arrived together shared a model call
    assert sum(k * v for k, v in sizes.items()) - before == n * steps
    for c in clients:
        c.close()


def test_one_thousand_fuzzed_requests_then_a_good_client_is_still_served(server, local):
    rng = np.random.default_rng(0)
    kinds = ["act", "predict_chunk", "reset", "metadata", "fly", "", 3]

    def random_value(depth=0):
        choice = rng.integers(0, 9 if depth < 5 else 5)
        if choice == 0:
            return int(rng.integers(-(2**40), 2**40))
        if choice == 1:
            return float(rng.normal())
        if choice == 2:
            return rng.bytes(int(rng.integers(0, 40)))
        if choice == 3:
            return "".join(chr(c) for c in rng.integers(32, 0x2FF, int(rng.integers(0, 12))))
        if choice == 4:
            return [None, True, False][int(rng.integers(0, 3))]
        if choice in (5, 6):
            return {str(random_value(depth + 1))[:8]: random_value(depth + 1) for _ in range(int(rng.integers(0, 4)))}
        if choice == 7:
            return [random_value(depth + 1) for _ in range(int(rng.integers(0, 4)))]
        dtype = ["uint8", "float32", "float64", "int64", "float16", "<U3", "bool", "V4"][int(rng.integers(0, 8))]
        shape = [int(x) for x in rng.integers(-2, 70, int(rng.integers(0, 6)))]
        return {"dtype": dtype, "shape": shape, "data": rng.bytes(int(rng.integers(0, 300)))}

    def fuzzed(i):
        mode = i % 5
        if mode == 0:
            return rng.bytes(int(rng.integers(0, 200)))
        if mode == 1:
            return msgpack.packb(random_value(), use_bin_type=True)
        obs = good_obs()
        if mode == 2:  # a real observation with one part replaced by something random
            part = ["image", "wrist_image", "instruction", "state", "images"][int(rng.integers(0, 5))]
            if part in obs["images"]:
                obs["images"][part] = random_value()
            else:
                obs[part] = random_value()
        elif mode == 3:  # wrong dtypes and shapes of real images, NaN, oversized
            img = [np.zeros((int(rng.integers(1, 80)), 64, int(rng.integers(1, 5))), np.uint8),
                   np.full((64, 64, 3), np.nan, np.float32), np.ones((3, 64, 64), np.float64) * 2,
                   np.zeros((BIG, 2, 3), np.uint8), np.zeros((64, 64, 3), np.int64)][int(rng.integers(0, 5))]  # fmt: skip
            obs["images"]["image"] = img
            obs["state"] = np.array([np.nan, 1.0]) if rng.integers(0, 2) else np.zeros(MAX_IMAGE_SIDE + 1)
        else:
            return msgpack.packb(
                {"kind": kinds[int(rng.integers(0, len(kinds)))], "obs": random_value()}, use_bin_type=True
            )
        return pack({"kind": "act", "obs": obs})

    ws, errors, replies = raw_connection(server.url), 0, 0
    try:
        for i in range(1000):
            try:
                ws.send(fuzzed(i))
                reply = unpack(ws.recv(timeout=30))
            except Exception:  # the server closed this connection (e.g. a frame it cannot read): open another
                ws.close()
                ws = raw_connection(server.url)
                continue
            replies += 1
            errors += reply["kind"] == "error"
            assert reply["kind"] in ("error", "act", "predict_chunk", "reset", "metadata")
    finally:
        ws.close()
    assert replies >= 990 and errors >= 900
    obs = observations(3, seed=7)
    local.reset()
    with PolicyClient(server.url) as client:
        client.reset()
        assert all(np.array_equal(local.act(o), client.act(o)) for o in obs)
    health = healthz(server.url)
    assert health["status"] == "ok" and health["errors"] >= errors


def test_a_message_over_the_size_limit_closes_only_its_connection(server, local):
    ws = raw_connection(server.url)
    ws.send(b"\0" * (server.server.max_message + 1))
    with pytest.raises(ConnectionClosed, match="1009"):  # message too big
        ws.recv(timeout=30)
    with PolicyClient(server.url) as client:
        assert np.array_equal(client.predict_chunk(good_obs()), local.predict_chunk(good_obs()))


def test_a_client_leaving_mid_request_does_not_disturb_the_others(server, local):
    obs = good_obs()
    leavers = [raw_connection(server.url) for _ in range(4)]
    with PolicyClient(server.url) as stayer:
        for ws in leavers:
            ws.send(pack({"kind": "predict_chunk", "obs": obs}))
            ws.close()  # before the reply
        assert np.array_equal(stayer.predict_chunk(obs), local.predict_chunk(obs))
    assert healthz(server.url)["status"] == "ok"


def healthz(url) -> dict:
    with urllib.request.urlopen(url.replace("ws://", "http://") + "/healthz", timeout=10) as response:
        assert response.status == 200 and response.headers["Content-Type"] == "application/json"
        return json.loads(response.read())


def test_healthz_answers_200_with_counters(server):
    health = healthz(server.url)
    assert health["status"] == "ok" and {"connections", "requests", "errors", "batches"} <= set(health)


def test_token_refused_when_missing_or_wrong_and_never_logged(checkpoint, local, caplog):
    caplog.set_level(logging.INFO, logger="vla0.serve")
    srv = PolicyServer(Policy.from_pretrained(checkpoint, device="cpu"), token="s3cret-t0ken")
    with ServerThread(srv) as thread:
        with pytest.raises(ServerUnavailable, match=r"refused the connection: no token was given \(HTTP 401\)"):
            PolicyClient(thread.url)
        with pytest.raises(ServerUnavailable, match=r"refused the connection: the token is wrong \(HTTP 401\)"):
            PolicyClient(thread.url, token="guess-wh4t")
        with PolicyClient(thread.url, token="s3cret-t0ken") as client:
            assert np.array_equal(client.predict_chunk(good_obs()), local.predict_chunk(good_obs()))
        assert healthz(thread.url)["status"] == "ok"  # a health check needs no token (it tells no secrets)
    logged = "\n".join(r.getMessage() for r in caplog.records)
    assert "missing token" in logged and "wrong token" in logged
    assert "s3cret-t0ken" not in logged and "guess-wh4t" not in logged


def test_a_served_error_reaches_the_client_as_one_line(server):
    with PolicyClient(server.url) as client:
        with pytest.raises(ServerError, match=r"camera 'wrist_image' is missing; this policy reads"):
            client.act({"images": {"image": np.zeros((8, 8, 3), np.uint8)}, "instruction": "x"})
        assert client.act(good_obs()).shape == (3,)  # the connection is still good


STATE_META = {"cameras": ["observation.images.front"], "use_state": True, "state_dim": 4}
STATE_CASES = [  # LeRobot's flat form, checked against a state-prompted checkpoint's metadata
    ("no state", {"observation.state": None}, "trained with a 4-D state in its prompt: obs['state'] has none"),
    ("3 values", {"observation.state": [0.0, 1.0, 2.0]}, "trained with a 4-D state in its prompt: obs['state'] has 3 values"),
    ("too many values", {"observation.state": np.zeros(2000)}, "obs['state'] has 2000 values, over the limit of 1024"),
    ("instruction too long", {"task": "x" * 5000}, "the instruction has 5000 characters, over the limit of 4096"),
]  # fmt: skip


@pytest.mark.parametrize("change, message", [(c, m) for _, c, m in STATE_CASES], ids=[n for n, _, _ in STATE_CASES])
def test_the_state_and_instruction_a_checkpoint_reads_are_checked(change, message):
    from vla0.serve.server import check_observation

    obs = {"observation.images.front": np.zeros((8, 8, 3), np.uint8), "task": "pick", "observation.state": [1, 2, 3, 4]}
    good = check_observation(obs, STATE_META)
    assert set(good) == {"images", "instruction", "state"} and list(good["images"]) == ["observation.images.front"]
    with pytest.raises(UserError, match=re.escape(message)):
        check_observation({**obs, **change}, STATE_META)


SERVE_ERRORS = [
    (["--host", "0.0.0.0"], "refusing to listen on 0.0.0.0 without a token: anyone who can reach it could drive the robot"),
    (["--host", "robot-lab.local"], "refusing to listen on robot-lab.local without a token"),
    (["--token-file", "/nonexistent/token"], "--token-file /nonexistent/token: No such file or directory"),
    (["--token", " "], "the token is empty"),
    (["--max-batch", "0"], "--max-batch must be >= 1, got 0"),
    (["--port", "70000"], "--port must be 0..65535, got 70000"),
]  # fmt: skip


@pytest.mark.parametrize("flags, message", SERVE_ERRORS, ids=[" ".join(f) for f, _ in SERVE_ERRORS])
def test_serve_refuses_bad_start_up_flags_in_one_line(checkpoint, capsys, flags, message):
    assert main(["serve", "--policy", str(checkpoint), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vla0 serve: error: ") and message in err and "\n" not in err


@pytest.mark.slow  # a `vla0 serve` process (~10 s); the in-process server tests above are the fast ones
def test_the_serve_command_serves_with_a_token_file_and_stops_on_ctrl_c(checkpoint, local, tmp_path):
    (tmp_path / "token").write_text("t0ken-from-file\n")
    cmd = [sys.executable, "-m", "vla0.cli", "serve", "--policy", str(checkpoint), "--port", "0",
           "--token-file", str(tmp_path / "token"), "--max-batch", "4"]  # fmt: skip
    # Ctrl-C as a terminal sends it: a test run started in the background (`cmd &` in a script)
    # inherits SIGINT ignored, and Python then never turns it into KeyboardInterrupt.
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        for line in proc.stderr:
            found = re.search(r"serving .* on (ws://127\.0\.0\.1:\d+) \(max batch 4, token required\)", line)
            if found:
                break
        else:
            pytest.fail(f"vla0 serve exited with {proc.wait()}")
        with PolicyClient(found.group(1), token="t0ken-from-file") as client:
            assert (
                client.metadata["checkpoint"] == str(checkpoint.resolve())
                and len(client.metadata["policy_digest"]) == 16
            )
            assert np.array_equal(client.predict_chunk(good_obs()), local.predict_chunk(good_obs()))
        proc.send_signal(signal.SIGINT)
        _, rest = proc.communicate(timeout=60)
        assert proc.returncode == 130 and "vla0 serve: interrupted" in rest
        assert "t0ken-from-file" not in rest
    finally:
        proc.kill()
        proc.wait()


def test_serve_refuses_a_missing_checkpoint(capsys, tmp_path):
    assert main(["serve", "--policy", str(tmp_path / "nope")]) == 2
    assert "is not a checkpoint folder" in capsys.readouterr().err
