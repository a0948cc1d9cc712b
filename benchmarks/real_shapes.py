"""The reference model's real shapes on the CPU: Qwen2.5-VL-3B-Instruct's published config
with the text layers cut to --layers (everything else as published), random weights, the
LIBERO preset (two 256x256 cameras, centre-cropped to 224, tiled 448x224; H = 8, D = 7,
B = 1000). One training step and one constrained chunk generation; prints a markdown table.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/real_shapes.py [--dtype auto|bfloat16|float32] [--optimizer sgd]

Peak memory is the process's peak resident set (``ru_maxrss``) after each phase. Times are
wall clock, with the process's CPU seconds beside them: on a shared machine the wall time
depends on the neighbours, the CPU time much less.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

GIB = 1024**3


def peak_rss() -> int:
    """Peak resident set of this process so far, in bytes (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class Timer:
    """Wall and CPU seconds of a block."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu

    def __str__(self):
        return f"{self.wall:.1f} s ({self.cpu:.1f} s CPU)"


def libero_sample(rng: np.random.Generator, actions: bool = True) -> dict:
    s = {"images": {c: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
         "instruction": "put the black bowl on the plate"}  # fmt: skip
    if actions:
        s["actions"] = rng.uniform(-1, 1, (8, 7))
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int, default=2, help="text layers (published: 36)")
    ap.add_argument("--dtype", choices=["auto", "float32", "bfloat16"], default="auto",
                    help="auto: bfloat16 where the CPU multiplies it natively, else float32 (vla0.testing.shapes.cpu_dtype)")
    ap.add_argument("--optimizer", choices=["sgd", "adamw"], default="sgd",
                    help="adamw keeps two more copies of the weights")  # fmt: skip
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from vla0.config import libero_policy
    from vla0.model.vlm import VLA0Model
    from vla0.testing.shapes import (
        MODEL_ID,
        build_qwen25_vl_3b,
        build_qwen25_vl_3b_processor,
        cpu_dtype,
        expected_parameters,
    )
    from vla0.testing.tiny import count_parameters

    dtype = cpu_dtype() if args.dtype == "auto" else getattr(torch, args.dtype)
    args.dtype = str(dtype).removeprefix("torch.")
    with Timer() as build:
        vlm = build_qwen25_vl_3b(args.layers, dtype=dtype)
        processor = build_qwen25_vl_3b_processor()
        config = libero_policy()
        config.action.low, config.action.high = [-1.0] * 7, [1.0] * 7
        model = VLA0Model(vlm, processor, config)
    n_params = count_parameters(vlm)
    assert n_params == expected_parameters(args.layers)["total"], "transformers built other shapes than published"
    rss_build = peak_rss()

    rng = np.random.default_rng(0)
    samples = [libero_sample(rng) for _ in range(args.batch_size)]
    feats = [model.encode(s, train=True, rng=rng) for s in samples]
    f, chat = feats[0], model.chat
    vision = int((f["input_ids"] == vlm.config.image_token_id).sum())
    supervised = int((f["labels"] != -100).sum())
    total = len(f["input_ids"])
    tail = len(chat.end_ids) + len(chat.trailer_ids)
    n_action = len(model.codec.encode(samples[0]["actions"]))  # one token per digit or space
    masked = n_action + len(chat.end_ids) - supervised  # the masked action augmentation's "?" tokens
    prompt_text = total - tail - n_action - vision
    batch = model.collate(feats)
    opt_cls = torch.optim.SGD if args.optimizer == "sgd" else torch.optim.AdamW
    opt = opt_cls(vlm.parameters(), lr=1e-5)
    vlm.train()
    with Timer() as step:
        loss = model.loss(batch)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    rss_step = peak_rss()
    del opt

    with Timer() as gen:
        results, texts = model.predict([libero_sample(rng, actions=False)])
    gen_tokens = len(model.tokenizer.encode(texts[0], add_special_tokens=False))
    rss_gen = peak_rss()

    parts = expected_parameters(args.layers)
    rows = [
        ("model", f"{MODEL_ID} config, text layers cut to {args.layers} of 36, random weights, {args.dtype}"),
        ("parameters", f"{n_params:,} (vision {parts['vision']:,}, embedding {parts['embedding']:,}, "
                       f"text layers {parts['text_layers']:,}); all 36 layers: {expected_parameters()['total']:,}"),
        ("tokens per training sample", f"{total} = {prompt_text} prompt text + {vision} vision + {n_action} action "
                                       f"+ {tail} end of turn; {supervised} in the loss after masking {masked}"),
        ("training step", f"{step} (batch {args.batch_size}, loss {loss.item():.2f}, {args.optimizer})"),
        ("chunk generation", f"{gen} ({gen_tokens} tokens, chunk {list(results[0].actions.shape)})"),
        ("build", f"{build}"),
        ("peak memory", f"{rss_build / GIB:.1f} GiB built, {rss_step / GIB:.1f} GiB after the step, "
                        f"{rss_gen / GIB:.1f} GiB after generation"),
        ("threads", f"{args.threads}"),
    ]  # fmt: skip
    print("| figure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
