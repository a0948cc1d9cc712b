"""Shared fixtures, built once per test process (`make test` runs two: pytest-xdist).

``tiny_model_dir`` / ``tiny_model``: a tiny random Qwen2.5-VL with a small byte-level vocabulary
(512 rows, Qwen2's pre-tokenisation: digits and spaces single): fast, for every behaviour
that does not depend on real token ids. ``qwen_model_dir`` / ``qwen_vlm`` / ``processor`` /
``tokenizer``: the same model with the real Qwen2 vocabulary (151,936 rows), for token ids and
the chat template, loaded once per process. ``smolvlm_model_dir``: a tiny random SmolVLM2 (another model family, small
vocabulary). Tests that run simulators or several processes are marked ``slow``
(``make test-fast`` leaves them out; ``make test`` runs everything).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported: OpenMP's busy-waiting threads starve other processes on few cores
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


SMALL_VOCAB = 512


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    """Small vocabulary: fast."""
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    return make_tiny_model(tmp_path_factory.mktemp("tiny"), TinyModelConfig(vocab_size=SMALL_VOCAB))


def built_once_per_run(tmp_path_factory, name: str, build):
    """``build(folder)`` once per test run: under pytest-xdist the first worker to need the folder
    builds it (the others wait for it, then read it). For read-only fixtures that are slow to build."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    from filelock import FileLock

    folder = tmp_path_factory.getbasetemp().parent / name  # this run's, seen by all its workers
    with FileLock(f"{folder}.lock"):
        done = folder.with_name(f"{name}.done")  # beside it: copies of the folder stay the build's files
        if not done.is_file():
            folder.mkdir(exist_ok=True)
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def qwen_model_dir(tmp_path_factory):
    """The real Qwen2 vocabulary: for token ids and the chat template. Built once per run
    (converting the 151,643-token tiktoken file takes seconds)."""
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    return built_once_per_run(tmp_path_factory, "tiny-qwen", lambda folder: make_tiny_model(folder, TinyModelConfig()))


@pytest.fixture(scope="session")
def smolvlm_model_dir(tmp_path_factory):
    """A tiny SmolVLM2 (SmolVLMForConditionalGeneration + SmolVLMProcessor), small vocabulary."""
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    return make_tiny_model(tmp_path_factory.mktemp("tiny-smolvlm"), TinyModelConfig(family="smolvlm"))


@pytest.fixture(scope="session")
def qwen_vlm(qwen_model_dir):
    """The real-vocabulary model and processor -> (vlm, processor), loaded once per process
    (~2.5 s, nearly all of it the 151,643-token tokenizer). ``VLA0Model(*qwen_vlm, config)`` pins
    the processor's image size in place: such tests all use 56 px; copy the processor to pin another."""
    from vla0.model.vlm import load_vlm

    return load_vlm(str(qwen_model_dir))


@pytest.fixture(scope="session")
def processor(qwen_vlm):
    return qwen_vlm[1]


@pytest.fixture(scope="session")
def tokenizer(processor):
    return processor.tokenizer


def make_policy_config(model_dir, tile=True, cameras=("image", "wrist_image"), size=56, horizon=4, dims=7, bins=100):
    from vla0.config import ActionConfig, PolicyConfig
    from vla0.recipe.images import ImageConfig

    return PolicyConfig(
        model=str(model_dir),
        action=ActionConfig(horizon=horizon, bins=bins, low=[-1.0] * dims, high=[1.0] * dims),
        images=ImageConfig(cameras=list(cameras), size=size, tile=tile),
    )


def random_sample(rng, cameras=("image", "wrist_image"), horizon=4, dims=7, side=64, with_actions=True):
    s = {
        "images": {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in cameras},
        "instruction": "put the red block in the bowl",
    }
    if with_actions:
        s["actions"] = rng.uniform(-1, 1, (horizon, dims))
    return s


def left_padded_observations(seed: int, n: int) -> list[dict]:
    """``n`` observations whose prompts differ in length: a batch of them is left-padded."""
    rng = np.random.default_rng(seed)
    obs = [random_sample(rng, with_actions=False) for _ in range(n)]
    for i, o in enumerate(obs):
        o["instruction"] = "x" * (i + 1) + " open the drawer"  # prompts of different lengths: left padding
    return obs


@pytest.fixture(scope="session")
def qwen3_vl_model_dir(tmp_path_factory):
    """The tiny Qwen3-VL, small vocabulary."""
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    folder = tmp_path_factory.mktemp("tiny-qwen3-vl")
    return make_tiny_model(folder, TinyModelConfig(family="qwen3_vl", vocab_size=SMALL_VOCAB))


@pytest.fixture(scope="session")
def tiny_model(tiny_model_dir):
    from vla0.model.vlm import VLA0Model

    return VLA0Model.from_pretrained(str(tiny_model_dir), make_policy_config(tiny_model_dir))


def overfit_model(model_dir, cfg, steps: int, lr: float):
    """Train a fresh model on two fixed samples for ``steps`` -> (model, samples, losses)."""
    from vla0.model.vlm import VLA0Model

    torch.manual_seed(0)
    model = VLA0Model.from_pretrained(str(model_dir), cfg)
    rng = np.random.default_rng(0)
    samples = [random_sample(rng, horizon=2, dims=3) for _ in range(2)]
    samples[1]["instruction"] = "open the top drawer"
    batch = model.collate([model.encode(s) for s in samples])
    opt = torch.optim.AdamW(model.vlm.parameters(), lr=lr, weight_decay=0.0)
    model.vlm.train()
    losses = []
    for _ in range(steps):
        loss = model.loss(dict(batch))
        loss.backward()
        opt.step()
        opt.zero_grad()
        losses.append(loss.item())
    model.vlm.eval()
    return model, samples, losses


@pytest.fixture(scope="session")
def served_checkpoint(tiny_model_dir, tmp_path_factory):
    """A saved checkpoint whose actions depend on instruction and images (2 steps x 3 dims, B = 20),
    for tests/test_serve.py and tests/test_client.py (read only). Trained once per run."""

    def build(folder):
        model, _, _ = overfit_model(tiny_model_dir, make_policy_config(tiny_model_dir, horizon=2, dims=3, bins=20), 60,
                                    3e-3)  # fmt: skip
        model.save_pretrained(folder / "ckpt")

    return built_once_per_run(tmp_path_factory, "served", build) / "ckpt"


@pytest.fixture(scope="module")
def checkpoint(served_checkpoint):
    """``served_checkpoint`` by the name the serving and client tests use (a module may define its own)."""
    return served_checkpoint


@pytest.fixture(scope="module")
def local(checkpoint):
    """That checkpoint as a local Policy on the CPU: what a served one must answer like."""
    from vla0.policy.local import Policy

    return Policy.from_pretrained(checkpoint, device="cpu")


def trajectory_episode(horizon: int, length: int):
    """One smooth 3-D trajectory and ``length`` observations of random images -> (episode, trajectory)."""
    rng = np.random.default_rng(0)
    t = np.arange(length + horizon)
    trajectory = np.stack([np.sin(t / 3), np.cos(t / 4), np.linspace(-0.8, 0.8, t.size)], 1)
    episode = []
    for i in range(length):
        image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
        episode.append({"images": {"image": image, "wrist_image": image}, "instruction": f"step {i}"})
    return episode, trajectory


def trajectory_model(model_dir, horizon: int, dims: int, bins: int):
    from vla0.model.vlm import VLA0Model

    assert dims == 3, "the trajectory has 3 dimensions"
    return VLA0Model.from_pretrained(str(model_dir), make_policy_config(model_dir, horizon=horizon, dims=dims, bins=bins))


def overfit_trajectory(model_dir, horizon: int, dims: int, bins: int, length: int):
    """A fresh tiny model overfit to one episode: observation t -> actions t..t+H-1 of one smooth
    trajectory (3-D), so that consecutive chunks overlap as a trained policy's do -> (model, episode)."""
    torch.manual_seed(0)
    model = trajectory_model(model_dir, horizon, dims, bins)
    episode, trajectory = trajectory_episode(horizon, length)
    batch = model.collate([model.encode({**o, "actions": trajectory[i : i + horizon]}) for i, o in enumerate(episode)])
    opt = torch.optim.AdamW(model.vlm.parameters(), lr=3e-3, weight_decay=0.0)
    model.vlm.train()
    for _ in range(130):
        model.loss(dict(batch)).backward()
        opt.step()
        opt.zero_grad()
    model.vlm.eval()
    return model, episode


TRAJECTORY = (4, 3, 100, 8)  # H, D, B and observations of the episode the decoding tests train on


@pytest.fixture(scope="session")
def trained(tiny_model_dir, tmp_path_factory):
    """A tiny model overfit to one smooth trajectory (``overfit_trajectory`` at ``TRAJECTORY``)
    -> (model, episode), for tests/test_decode.py and tests/test_serve_decode.py: consecutive
    chunks overlap as a trained policy's do. Trained once per run; every worker loads its weights."""

    def build(folder):
        model, _ = overfit_trajectory(tiny_model_dir, *TRAJECTORY)
        torch.save(model.vlm.state_dict(), folder / "weights.pt")

    weights = built_once_per_run(tmp_path_factory, "trained-trajectory", build) / "weights.pt"
    horizon, dims, bins, length = TRAJECTORY
    model = trajectory_model(tiny_model_dir, horizon, dims, bins)
    model.vlm.load_state_dict(torch.load(weights, weights_only=True))
    model.vlm.eval()
    return model, trajectory_episode(horizon, length)[0]
