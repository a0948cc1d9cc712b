"""``vla0.serve.client`` and the wire format: the robot side of ``vla0 serve``.

The codec round-trips every admitted dtype exactly and refuses the rest by name; the client
imports and acts with torch unimportable; after a server restart mid-episode it refuses to act
until reset() reconnects, refuses a restarted server that serves another checkpoint, and times
out with one clear line (tests/test_client_episodes.py: lost connections in detail); ``vla0
eval metaworld --policy ws://...`` runs through it and records the served checkpoint."""

import json
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import make_policy_config, random_sample

from vla0.cli import main
from vla0.errors import UserError
from vla0.policy.local import Policy
from vla0.policy.observations import as_observation
from vla0.serve.client import EpisodeLost, PolicyClient, ServerTimeout, ServerUnavailable
from vla0.serve.server import PolicyServer, ServerThread
from vla0.serve.wire import DTYPES, Limits, WireError, from_wire, pack, to_wire, unpack
from vla0.sim.identity import checkpoint_identity

REPO = Path(__file__).resolve().parents[1]


def obs_stream(n, seed=0):
    rng = np.random.default_rng(seed)
    obs = [random_sample(rng, with_actions=False) for _ in range(n)]
    for o in obs[1::2]:
        o["instruction"] = "open the top drawer"
    return obs


# -- the wire format ---------------------------------------------------------------------
def test_every_admitted_dtype_round_trips_exactly_and_others_are_converted_or_refused():
    rng = np.random.default_rng(0)
    values = {name: (rng.normal(size=(2, 3, 4)) * 100).astype(name) for name in DTYPES}
    values["big_endian"] = np.arange(6, dtype=">f8").reshape(2, 3)
    values["nan"] = np.array([np.nan, np.inf, -0.0])
    message = {"kind": "act", "obs": values, "text": "ünïcode", "n": [1, 2.5, None, True], "raw": b"\x00\x01"}
    back = unpack(pack(message))
    for name in DTYPES:
        assert back["obs"][name].dtype == np.dtype(name) and np.array_equal(back["obs"][name], values[name])
        assert back["obs"][name].flags.writeable
    assert back["obs"]["big_endian"].dtype == np.float64 and np.array_equal(
        back["obs"]["big_endian"], values["big_endian"]
    )
    assert np.array_equal(back["obs"]["nan"], values["nan"], equal_nan=True)
    assert (back["text"], back["n"], back["raw"]) == ("ünïcode", [1, 2.5, None, True], b"\x00\x01")
    # exact conversions: narrower ints -> int64, float16 -> float32
    assert unpack(pack({"kind": "x", "a": np.array([-3, 7], np.int16)}))["a"].dtype == np.int64
    assert unpack(pack({"kind": "x", "a": np.array([0.5], np.float16)}))["a"].dtype == np.float32
    assert unpack(pack({"kind": "x", "a": np.float32(0.25)}))["a"] == 0.25


WIRE_REFUSED = [
    ("bool array", {"a": np.array([True])}, "arrays of dtype bool cannot be sent"),
    ("complex array", {"a": np.array([1j])}, "arrays of dtype complex128 cannot be sent"),
    ("string array", {"a": np.array(["x"])}, "arrays of dtype <U1 cannot be sent"),
    ("uint64 too big", {"a": np.array([2**63], np.uint64)}, "arrays of dtype uint64 cannot be sent"),
    ("int key", {1: 2}, "map keys must be strings, got int 1"),
    ("an object", {"a": object()}, "a object cannot be sent"),
    ("a set", {"a": {1}}, "a set cannot be sent"),
]  # fmt: skip


@pytest.mark.parametrize("message, error", [(m, e) for _, m, e in WIRE_REFUSED], ids=[n for n, _, _ in WIRE_REFUSED])
def test_values_the_wire_cannot_carry_are_refused_by_name(message, error):
    with pytest.raises(WireError, match=error.replace("(", r"\(")):
        pack({"kind": "x", **message})


def test_decoding_checks_bounds_before_it_allocates():
    limits = Limits(max_array_elements=100)
    with pytest.raises(WireError, match=r"obs.image: an array of shape \[1000, 1000\] has 1000000 elements"):
        from_wire({"obs": {"image": {"dtype": "uint8", "shape": [1000, 1000], "data": b""}}}, limits)
    assert from_wire({"obs": {"image": {"dtype": "uint8", "shape": [2, 5], "data": b"\0" * 10}}}, limits)["obs"][
        "image"
    ].shape == (2, 5)
    with pytest.raises(WireError, match="nested more than 8 levels"):
        to_wire({"a": [[[[[[[[[[1]]]]]]]]]]})


# -- observations: vla0's dict and LeRobot's flat form ------------------------------------
def test_lerobot_flat_form_becomes_vla0_dict():
    img = np.zeros((4, 4, 3), np.uint8)
    obs = as_observation({"observation.images.top": img, "observation.image": img, "observation.state": [1, 2],
                          "task": "pick", "observation.environment_state": 7})  # fmt: skip
    assert set(obs) == {"images", "instruction", "state", "observation.environment_state"}
    assert set(obs["images"]) == {"top", "image"} and obs["instruction"] == "pick"
    assert obs["state"].dtype == np.float64 and obs["state"].tolist() == [1.0, 2.0]
    assert as_observation({"images": {"a": img}, "instruction": "x", "state": np.ones((1, 3))})["state"].shape == (3,)


OBS_REFUSED = [
    ("not a dict", [1], "an observation must be a dict, got list"),
    ("both forms", {"images": {}, "observation.images.a": 1}, "mixes vla0's 'images' with LeRobot's"),
    ("NaN state", {"images": {}, "state": [0.0, float("nan")]}, r"obs\['state'\] holds NaN or infinite values"),
    ("state text", {"images": {}, "state": "up"}, r"obs\['state'\] must be a vector of numbers"),
    ("state 2x2", {"images": {}, "state": np.zeros((2, 2))}, r"obs\['state'\] must be a vector, got shape \(2, 2\)"),
]  # fmt: skip


@pytest.mark.parametrize("obs, error", [(o, e) for _, o, e in OBS_REFUSED], ids=[n for n, _, _ in OBS_REFUSED])
def test_bad_observations_are_one_line(obs, error):
    with pytest.raises(UserError, match=error):
        as_observation(obs)


# -- the client ----------------------------------------------------------------------------
def test_the_client_imports_and_acts_without_torch(checkpoint, local):
    """A robot-side install: torch, transformers and PIL cannot be imported at all."""
    obs = obs_stream(1)[0]
    srv = PolicyServer(Policy.from_pretrained(checkpoint, device="cpu"))
    script = textwrap.dedent(f"""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "torchvision", "transformers", "PIL", "lerobot"):
                    raise ImportError(f"blocked: {{name}}")
        sys.meta_path.insert(0, Block())
        import numpy as np
        from vla0.serve.client import PolicyClient
        rng = np.random.default_rng(0)
        obs = {{"images": {{k: np.frombuffer(bytes.fromhex(v), np.uint8).reshape(64, 64, 3) for k, v in {{
            {", ".join(f"{k!r}: {v.tobytes().hex()!r}" for k, v in obs["images"].items())}}}.items()}},
            "instruction": {obs["instruction"]!r}}}
        chunk = PolicyClient(sys.argv[1]).predict_chunk(obs)
        print(chunk.tobytes().hex())
        print(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "transformers", "PIL")))
    """)
    with ServerThread(srv) as thread:
        out = subprocess.run([sys.executable, "-c", script, thread.url], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    chunk_hex, modules = out.stdout.split()[:2]
    assert bytes.fromhex(chunk_hex) == local.predict_chunk(obs).tobytes()
    assert modules == "[]"


def test_the_client_reconnects_after_a_restart_and_refuses_another_checkpoint(checkpoint, local):
    obs = obs_stream(4)
    policy = Policy.from_pretrained(checkpoint, device="cpu")
    first = ServerThread(PolicyServer(policy, extra={"policy_digest": "aaa"})).start()
    client = PolicyClient(first.url, timeout=30)
    local.reset()
    assert np.array_equal(client.act(obs[0]), local.act(obs[0]))
    first.stop()
    with ServerThread(PolicyServer(policy, extra={"policy_digest": "aaa"}), port=first.port):
        with pytest.raises(EpisodeLost, match="lost mid-episode"):  # the server's ensembling queue went with it
            client.act(obs[1])
        client.reset()  # reconnects: a new episode
        local.reset()
        assert [np.array_equal(client.act(o), local.act(o)) for o in obs[1:]] == [True] * 3
    with ServerThread(PolicyServer(policy, extra={"policy_digest": "bbb"}), port=first.port):
        with pytest.raises(ServerUnavailable, match="now serves another checkpoint .*digest bbb; it served aaa"):
            client.reset()
    client.close()


def test_a_closed_client_refuses_calls_instead_of_reconnecting(checkpoint):
    policy = Policy.from_pretrained(checkpoint, device="cpu")
    with ServerThread(PolicyServer(policy)) as thread:
        with PolicyClient(thread.url, timeout=30) as client:
            client.reset()
        for call in (client.reset, lambda: client.act(obs_stream(1)[0])):
            with pytest.raises(UserError, match=r"this PolicyClient of ws://.* was closed: make a new PolicyClient"):
                call()
        assert client._ws is None  # nothing was reopened


class StuckPolicy(Policy):
    """The real policy, held until ``release`` is set (a server whose GPU is stuck)."""

    release = threading.Event()

    def predict_chunks(self, observations, *args, **kwargs):
        self.release.wait(timeout=60)
        return super().predict_chunks(observations, *args, **kwargs)


def test_no_reply_within_the_timeout_is_one_clear_error_and_the_next_call_recovers(checkpoint, local):
    stuck = StuckPolicy.from_pretrained(checkpoint, device="cpu")
    obs = obs_stream(1)[0]
    with ServerThread(PolicyServer(stuck)) as thread:
        client = PolicyClient(thread.url, timeout=0.5)
        with pytest.raises(ServerTimeout, match=r"no reply from ws://.* within 0.5 s to 'predict_chunk'") as e:
            client.predict_chunk(obs)
        assert "\n" not in str(e.value) and isinstance(e.value, TimeoutError)
        StuckPolicy.release.set()
        client.timeout = 30
        assert np.array_equal(client.predict_chunk(obs), local.predict_chunk(obs))  # a new connection, no stale reply
        client.close()


def test_an_unreachable_server_and_a_bad_address_are_one_line(tmp_path):
    with pytest.raises(ServerUnavailable, match=r"cannot reach a vla0 server at ws://127.0.0.1:9 within 0.3 s"):
        PolicyClient("ws://127.0.0.1:9", connect_timeout=0.3)
    with pytest.raises(UserError, match="starts with ws:// or wss://, got 'http://x'"):
        PolicyClient("http://x")


# -- vla0 eval through a served policy -------------------------------------------------------
@pytest.fixture(scope="module")
def metaworld_checkpoints(tiny_model_dir, tmp_path_factory):
    """Two 4-D checkpoints with Meta-World's cameras that differ only in their bins (and so in digest)."""
    from vla0.model.vlm import VLA0Model

    folders = []
    for bins in (20, 30):
        config = make_policy_config(tiny_model_dir, cameras=("corner", "gripperPOV"), dims=4, horizon=2, bins=bins)
        folder = tmp_path_factory.mktemp("mw") / f"ckpt{bins}"
        VLA0Model.from_pretrained(str(tiny_model_dir), config).save_pretrained(folder)
        folders.append(folder)
    return folders


def served(folder, port=0):
    identity = checkpoint_identity(folder)
    extra = {"checkpoint": identity["policy"], "policy_digest": identity["policy_digest"]}
    return ServerThread(PolicyServer(Policy.from_pretrained(folder, device="cpu"), extra=extra), port=port)


@pytest.mark.slow  # Meta-World episodes
def test_eval_metaworld_through_the_server_records_and_checks_the_served_checkpoint(
    metaworld_checkpoints, tmp_path, capsys
):
    a, b = metaworld_checkpoints
    argv = ["eval", "metaworld", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "3", "--image-size", "32"]
    assert main([*argv, "--policy", str(a), "--out", str(tmp_path / "local")]) == 0
    with served(a) as thread:
        assert main([*argv, "--policy", thread.url, "--out", str(tmp_path / "served")]) == 0
        assert main([*argv, "--policy", thread.url, "--ensemble", "none", "--out", str(tmp_path / "x")]) == 2
        assert (
            "--ensemble: a served policy ensembles on the server; give the flag to vla0 serve"
            in capsys.readouterr().err
        )
    run = json.loads((tmp_path / "served" / "run.json").read_text())
    assert run["policy"] == thread.url and run["served_checkpoint"] == str(a.resolve())
    assert run["policy_digest"] == checkpoint_identity(a)["policy_digest"] and run["ensemble"] == "v1"
    episodes = [json.loads((tmp_path / d / "episodes.jsonl").read_text().splitlines()[0]) for d in ("local", "served")]
    same = ("min_target_distance", "calls", "repaired_calls", "failed_calls")  # the physics saw the same actions
    for e in episodes:
        e["extra"] = {k: e["extra"][k] for k in same}
    assert episodes[0] == episodes[1]
    capsys.readouterr()
    with served(b, port=thread.port) as thread:  # the same address, another checkpoint: not this folder's policy
        assert main([*argv, "--policy", thread.url, "--out", str(tmp_path / "served")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    digests = checkpoint_identity(a)["policy_digest"], checkpoint_identity(b)["policy_digest"]
    assert (
        err.startswith("vla0 eval: error: ")
        and "holds episodes made by another run: policy_digest was "
        f"'{digests[0]}', now '{digests[1]}' (and served_checkpoint)"
        in err
    )


def test_eval_libero_accepts_a_served_policy_and_checks_it(checkpoint, capsys, tmp_path):
    with ServerThread(PolicyServer(Policy.from_pretrained(checkpoint, device="cpu"))) as thread:
        argv = ["eval", "libero", "--policy", thread.url, "--suites", "libero_spatial", "--episodes", "1",
                "--out", str(tmp_path)]  # fmt: skip
        assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the server's weight-loading bar
    assert err == "vla0 eval: error: this policy writes 3-D actions; LIBERO needs 7 (delta EEF pose + gripper)"


# -- packaging --------------------------------------------------------------------------------
@pytest.mark.slow  # a fresh venv and a pip resolve against the package index
def test_the_client_extra_pulls_no_model_stack(tmp_path):
    subprocess.run([sys.executable, "-m", "venv", str(tmp_path / "venv")], check=True, timeout=120)
    pip = tmp_path / "venv" / "bin" / "pip"
    report = tmp_path / "report.json"
    out = subprocess.run([str(pip), "install", "--dry-run", "--quiet", "--report", str(report), f"{REPO}[client]"],
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr
    names = {item["metadata"]["name"].lower() for item in json.loads(report.read_text())["install"]}
    assert {"vla0", "numpy", "msgpack", "websockets"} <= names
    assert not names & {"torch", "torchvision", "transformers", "lerobot", "pillow", "accelerate"}, names
