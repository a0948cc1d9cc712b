"""vla0 make-tiny-model DIR: a random-weight Qwen2.5-VL with the real Qwen2 vocabulary."""

from __future__ import annotations

import argparse
import dataclasses

from vla0.tiny import TinyModelConfig


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("make-tiny-model", help="build a tiny random-weight Qwen2.5-VL offline")
    p.add_argument("dir", help="output folder")
    for f in dataclasses.fields(TinyModelConfig):
        p.add_argument(f"--{f.name.replace('_', '-')}", type=int, default=f.default, help=f"default {f.default}")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vla0.tiny import count_parameters, make_tiny_model

    cfg = TinyModelConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TinyModelConfig)})
    out = make_tiny_model(args.dir, cfg)
    n = count_parameters(out)
    print(f"tiny Qwen2.5-VL ({n / 1e6:.2f}M parameters) written to {out}")
    return 0
