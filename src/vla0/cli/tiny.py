"""vla0 make-tiny-model DIR [--family qwen2_5_vl|qwen3_vl|smolvlm]: a random-weight VLM built offline
(Qwen2.5-VL with the real Qwen2 vocabulary by default; SmolVLM2 with a small trained vocabulary)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from vla0.errors import UserError
from vla0.storage.folders import not_a_folder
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


def check_new_folder(out: Path) -> None:
    """DIR may be written: a new or empty folder, below folders only (a checkpoint's weights are never
    replaced by random ones, nor its vla0_config.json left beside them)."""
    where = not_a_folder(out)
    if where is not None:
        raise UserError(f"{out} {where}, not a folder: give a new folder for the tiny model")
    if out.is_dir() and any(out.iterdir()):
        raise UserError(
            f"{out} is not empty: make-tiny-model writes only into a new or empty folder (nothing there was changed)"
        )


def run(args: argparse.Namespace) -> int:
    from vla0.model.families import family_named
    from vla0.testing.tiny import count_parameters, make_tiny_model

    cfg = TinyModelConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TinyModelConfig)})
    check_new_folder(Path(args.dir))
    out = make_tiny_model(args.dir, cfg)
    n = count_parameters(out)
    print(f"tiny {family_named(cfg.family).title} ({n / 1e6:.2f}M parameters) written to {out}")
    return 0
