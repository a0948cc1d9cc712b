"""vla0 make-tiny-model DIR [--family qwen2_5_vl|qwen3_vl|smolvlm]: a random-weight VLM built offline
(Qwen2.5-VL with the real Qwen2 vocabulary by default; SmolVLM2 with a small trained vocabulary)."""

from __future__ import annotations

import argparse
import dataclasses

from vla0.testing.tiny import FAMILIES, TinyModelConfig


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("make-tiny-model", help="build a tiny random-weight VLM offline (Qwen2.5-VL, Qwen3-VL or SmolVLM2)")
    p.add_argument("dir", help="output folder")
    p.add_argument("--family", choices=FAMILIES, default="qwen2_5_vl", help="model family (default qwen2_5_vl)")
    for f in dataclasses.fields(TinyModelConfig):
        if f.name == "family":
            continue
        p.add_argument(f"--{f.name.replace('_', '-')}", type=int, default=f.default, help=f"default {f.default}")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vla0.model.families import family_named
    from vla0.testing.tiny import count_parameters, make_tiny_model

    cfg = TinyModelConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TinyModelConfig)})
    out = make_tiny_model(args.dir, cfg)
    n = count_parameters(out)
    print(f"tiny {family_named(cfg.family).title} ({n / 1e6:.2f}M parameters) written to {out}")
    return 0
