"""Training throughput of the tiny model, and where the time goes.

Compares, in one run on the same data and model, vla0's sample encoding (the label mask
comes from template pieces derived once) with the approach of the reference code, which
renders and tokenizes the conversation a second time per sample (prompt alone, then
prompt + answer) and takes the labels from the difference.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/train_throughput.py --steps 20
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


class RenderTwiceEncoder:
    """Labels by rendering the prompt a second time per sample (the authors' approach)."""

    def __init__(self, encoder):
        self.e = encoder

    def encode(self, sample, train=False, rng=None):
        from vla0.recipe.chat import IGNORE, render
        from vla0.recipe.images import prepare_images
        from vla0.recipe.masking import mask_action_tokens
        from vla0.recipe.prompt import build_messages

        e = self.e
        rng = rng if rng is not None else np.random.default_rng()
        images = prepare_images(sample["images"], e.config.images, train=train, rng=rng)
        action_text = e.codec.encode(sample["actions"])
        n_img = e.config.images.num_images
        kw = {"add_vision_id": e.add_vision_id}
        full = render(e.processor, build_messages(e.system, n_img, sample["instruction"], None, action_text),
                      generation_prompt=False, **kw)  # fmt: skip
        prompt = render(e.processor, build_messages(e.system, n_img, sample["instruction"]), True, **kw)
        enc = e.processor(text=[full], images=[images], return_tensors="pt")
        prompt_len = e.processor(text=[prompt], images=[images], return_tensors="pt")["input_ids"].shape[1]
        ids = enc.pop("input_ids")[0].numpy().copy()
        enc.pop("attention_mask")
        labels = np.full_like(ids, IGNORE)
        end = prompt_len + len(action_text) + 1  # action characters + <|im_end|>
        labels[prompt_len:end] = ids[prompt_len:end]
        if train:
            mask_action_tokens(ids, labels, prompt_len, len(action_text), e.chat.mask_id, e.config.masking, rng)
        n = len(ids)
        extras = {k: v[0] for k, v in enc.items() if v.ndim == 2 and v.shape == (1, n)}
        return {"input_ids": ids, "labels": labels, "token_extras": extras,
                "vision": {k: v for k, v in enc.items() if k not in extras}}  # fmt: skip


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--size", type=int, default=112, help="camera side (two cameras, tiled)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from lerobot_utils import make_dataset

    from vla0.config import ActionConfig, PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.recipe.images import ImageConfig
    from vla0.testing.tiny import count_parameters, make_tiny_model
    from vla0.train.dataset import DataConfig, open_dataset, open_frames, to_sample

    tmp = Path(tempfile.mkdtemp())
    model_dir = make_tiny_model(tmp / "tiny")
    data = make_dataset(tmp / "data", episodes=4, length=40, side=128, dims=7)
    _, info = open_dataset(DataConfig(dataset=str(data)), None, horizon=8)
    frames = open_frames(info, 8)
    cfg = PolicyConfig(model=str(model_dir), action=ActionConfig(8, 1000, info.action_low.tolist(),
                       info.action_high.tolist()), images=ImageConfig(cameras=info.cameras, size=args.size))  # fmt: skip
    model = VLA0Model.from_pretrained(str(model_dir), cfg)
    print(f"tiny model: {count_parameters(model.vlm) / 1e6:.2f}M parameters; batch {args.batch_size}; "
          f"two {args.size}px cameras tiled; H=8 D=7 B=1000; {args.threads} thread(s)")  # fmt: skip
    opt = torch.optim.AdamW(model.vlm.parameters(), lr=1e-4)
    encoders = {"vla0 (template pieces, once)": model.encoder, "render twice per sample": RenderTwiceEncoder(model.encoder)}
    # Both encoders must produce the same tokens and labels (checked on the clean path).
    s0 = to_sample(frames[0], info)
    a, b = model.encoder.encode(s0), encoders["render twice per sample"].encode(s0)
    if not (np.array_equal(a["input_ids"], b["input_ids"]) and np.array_equal(a["labels"], b["labels"])):
        print(len(a["input_ids"]), len(b["input_ids"]), a["input_ids"][-70:], b["input_ids"][-70:])
        raise SystemExit("the two encoders disagree")
    rows = []
    for name, enc in encoders.items():
        load_t = encode_t = model_t = 0.0
        n = 0
        for step in range(args.steps + 2):
            t0 = time.perf_counter()
            idx = [(step * args.batch_size + i) % len(frames) for i in range(args.batch_size)]
            samples = [to_sample(frames[i], info) for i in idx]
            t1 = time.perf_counter()
            feats = [enc.encode(s, train=True, rng=np.random.default_rng(i)) for i, s in zip(idx, samples)]
            batch = model.encoder.collate(feats)
            t2 = time.perf_counter()
            loss = model.loss(batch)
            loss.backward()
            opt.step()
            opt.zero_grad()
            t3 = time.perf_counter()
            if step >= 2:  # warm-up steps excluded
                load_t, encode_t, model_t, n = load_t + t1 - t0, encode_t + t2 - t1, model_t + t3 - t2, n + 1
        total = load_t + encode_t + model_t
        rows.append((name, args.batch_size * n / total, load_t / n, encode_t / n, model_t / n))
    print("\n| encoding | samples/s | load s/step | encode s/step | model s/step |\n|---|---|---|---|---|")
    for name, sps, lt, et, mt in rows:
        print(f"| {name} | {sps:.2f} | {lt:.3f} | {et:.3f} | {mt:.3f} |")


if __name__ == "__main__":
    main()
