"""Tiny-model figures on this machine: parameters, training step, chunk generation.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/core.py [--vocab-size 0] [--size 224]

Shapes follow the paper's LIBERO setting: two cameras cropped to --size and tiled,
H = 8, D = 7, B = 1000 (56 integers, ~200 generated tokens).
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
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from vla0.config import ActionConfig, PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.recipe.images import ImageConfig
    from vla0.testing.tiny import TinyModelConfig, count_parameters, make_tiny_model

    d = make_tiny_model(Path(tempfile.mkdtemp()) / "tiny", TinyModelConfig(vocab_size=args.vocab_size))
    cfg = PolicyConfig(model=str(d), action=ActionConfig(8, 1000, [-1.0] * 7, [1.0] * 7),
                       images=ImageConfig(cameras=["image", "wrist_image"], size=args.size))  # fmt: skip
    model = VLA0Model.from_pretrained(str(d), cfg)
    rng = np.random.default_rng(0)
    side = round(args.size / 0.875)

    def sample(actions=True):
        s = {"images": {c: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
             "instruction": "put the black bowl on the plate"}  # fmt: skip
        if actions:
            s["actions"] = rng.uniform(-1, 1, (8, 7))
        return s

    opt = torch.optim.AdamW(model.vlm.parameters(), lr=1e-5)
    batch = model.collate([model.encode(sample(), train=True, rng=rng) for _ in range(args.batch_size)])
    times = []
    for _ in range(args.repeats + 1):
        t = time.perf_counter()
        model.loss(dict(batch)).backward()
        opt.step()
        opt.zero_grad()
        times.append(time.perf_counter() - t)
    step = float(np.median(times[1:]))
    obs = sample(actions=False)
    gen = {}
    for cache in (True, False):
        ts, n_tok = [], 0
        for _ in range(args.repeats + 1):
            feats = [model.encode(obs)]
            b = model.collate(feats, "left")
            t = time.perf_counter()
            ids = model.generate_ids(b, use_cache=cache, max_new_tokens=281)
            ts.append(time.perf_counter() - t)
            n_tok = len(ids[0])
        gen[cache] = (float(np.median(ts[1:])), n_tok)
    print(f"| tiny model ({'real Qwen2 vocabulary' if not args.vocab_size else f'vocabulary {args.vocab_size}'}) "
          f"| {count_parameters(model.vlm) / 1e6:.2f}M |")  # fmt: skip
    print(f"| training step, batch {args.batch_size}, {batch['input_ids'].shape[1]} tokens | {step:.2f} s |")
    for cache, (t, n) in gen.items():
        print(f"| one chunk, {n} tokens generated, KV cache {'on' if cache else 'off'} | {t:.2f} s |")


if __name__ == "__main__":
    main()
