"""Streaming: time to the first action against time to the whole chunk, batch 1, on this machine.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/streaming.py [--vocab-size 0] [--repeats 5]

A tiny random Qwen2.5-VL at LIBERO's shapes (two 224 px cameras tiled, H = 8, D = 7, B = 1000)
under the grammar constraint, so that every chunk is 56 canonical numbers (an untrained model
under ``tokens`` rarely closes a number). Per observation: ``Policy.act`` without streaming
(returns after the whole chunk), then with streaming: the time ``act`` takes to return (the
first action, ensembled) and the time until the chunk is whole (``Policy.wait``). The streamed
actions are checked equal to the plain ones. Prints the rows of docs/benchmarks.md's table.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vocab-size", type=int, default=0, help="0 = the real Qwen2 vocabulary")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--repeats", type=int, default=5, help="observations timed (after one warm-up)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from vla0.config import ActionConfig, PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.policy.local import Policy
    from vla0.recipe.ensemble import EnsembleConfig
    from vla0.recipe.images import ImageConfig
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    d = make_tiny_model(Path(tempfile.mkdtemp()) / "tiny", TinyModelConfig(vocab_size=args.vocab_size))
    cfg = PolicyConfig(model=str(d), action=ActionConfig(8, 1000, [-1.0] * 7, [1.0] * 7), constraint="grammar",
                       images=ImageConfig(cameras=["image", "wrist_image"], size=args.size))  # fmt: skip
    model = VLA0Model.from_pretrained(str(d), cfg)
    model.vlm.eval()
    rng = np.random.default_rng(0)
    side = round(args.size / 0.875)
    episode = [
        {
            "images": {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
            "instruction": "put the black bowl on the plate",
        }  # fmt: skip
        for _ in range(args.repeats + 1)
    ]
    rows = {}
    for mode in ("v1", "none"):
        ensemble = EnsembleConfig(mode=mode, execute_steps=8 if mode == "none" else 1)
        plain, streamed = Policy(model, ensemble), Policy(model, ensemble, streaming=True)
        whole, first, rest, tokens = [], [], [], 0
        for i, obs in enumerate(episode):
            t = time.perf_counter()
            expected = plain.act(obs)
            t_plain = time.perf_counter() - t
            t = time.perf_counter()
            action = streamed.act(obs)
            t_first = time.perf_counter() - t
            streamed.wait()
            t_whole = time.perf_counter() - t
            assert action.tobytes() == expected.tobytes(), "streaming changed an action"
            if mode == "none":  # each act a new chunk: its other 7 actions are not needed here
                plain.reset(), streamed.reset()
            if i:  # the first observation warms up
                whole.append(t_plain), first.append(t_first), rest.append(t_whole)
        tokens = plain.generated_tokens / plain.chunks
        rows[mode] = [1000 * float(np.median(x)) for x in (whole, first, rest)] + [tokens]
    vocab = "real Qwen2 vocabulary" if not args.vocab_size else f"vocabulary {args.vocab_size}"
    print(f"tiny model ({vocab}), {args.repeats} observations, median ms")
    print("| ensembling | act, not streaming | act, streaming: first action | chunk whole | tokens / chunk |")
    print("|---|---|---|---|---|")
    for mode, (plain_ms, first_ms, whole_ms, tokens) in rows.items():
        name = "v1, every step" if mode == "v1" else "none, execute 8"
        print(
            f"| {name} | {plain_ms:.0f} | {first_ms:.0f} ({first_ms / plain_ms:.0%}) | {whole_ms:.0f} | {tokens:.0f} |"
        )


if __name__ == "__main__":
    main()
