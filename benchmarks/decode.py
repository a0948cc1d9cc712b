"""Decoding side by side: the authors' decode loop against vla0's, same model, same observations.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/decode.py                        # (a) only
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/decode.py --policy quickstart/train/checkpoints/last

Methods, each timed on pre-encoded batches (the image processing is the same for all):
  1. baseline: the authors' loop re-created: ``generate`` with a logits processor that builds
     the allowed-token mask over the whole vocabulary in Python at every step, batch size 1
     (max_new_tokens as vla0's; the authors' 1024 only matters for text that never ends)
  2. vla0 greedy (tokens)  3. vla0 greedy (grammar)  4. vla0 speculative (tokens)
  5. one-step, k = 1 (greedy)  6. batched speculative, 4 and 16 streams per call
(a) a tiny random Qwen2.5-VL with the real vocabulary at the paper's LIBERO shapes (two 224 px
    cameras tiled, H 8, D 7, B 1000), on streams of random observations;
(b) ``--policy``: a trained checkpoint stepping through held-out Meta-World episodes with
    ensembling every step. Greedy and speculative run in lockstep on every step of every
    episode (actions compared); the first ``--timing-steps`` observations of each episode are
    kept and every method decodes them. Streams are episodes; each stream's draft is its own
    previous chunk.
Per chunk: wall ms, forward passes (a batched forward counts once per row it served),
generated tokens, accepted draft tokens.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402


class AuthorsMask:
    """The authors' constraint as they wrote it: every step, a -inf tensor the size of the
    vocabulary, then one Python assignment per allowed token."""

    def __init__(self, allowed: list[int]):
        self.allowed = set(allowed)

    def __call__(self, input_ids, scores):
        mask = torch.full_like(scores, float("-inf"))
        for token in self.allowed:
            mask[:, token] = 0
        return scores + mask


def baseline(model, batch) -> tuple[list[list[int]], list[dict]]:
    batch = {k: v for k, v in model._to_device(dict(batch)).items() if k != "labels"}
    max_new = model.codec.max_text_tokens(model.config.action.horizon) + len(model.chat.end_ids)
    out = model.vlm.generate(**batch, logits_processor=[AuthorsMask(model.chat.allowed_ids)], do_sample=False,
                             max_new_tokens=max_new, eos_token_id=model.chat.end_of_turn_id,
                             pad_token_id=model.chat.pad_id, temperature=None, top_p=None, top_k=None)  # fmt: skip
    rows = out[:, batch["input_ids"].shape[1] :].tolist()
    eot = model.chat.end_of_turn_id
    stats = [{"generated_tokens": len(r[: r.index(eot) + 1] if eot in r else r)} for r in rows]
    for s in stats:
        s.update(forward_passes=s["generated_tokens"], accepted_draft_tokens=0)
    return [r[: r.index(eot)] if eot in r else r for r in rows], stats


def run_methods(model, grammar, streams: list[list[dict]], single: int) -> list[dict]:
    """Every method over the same observations; single-stream methods over the first ``single``
    streams, interleaved step by step so that other load on the machine hits them alike."""
    import dataclasses

    from vla0.model.decode import shifted_draft
    from vla0.model.stats import DECODE_COUNTERS

    summed = [k for k in DECODE_COUNTERS if k != "model_calls"]  # model_calls: one per chunk, as "chunks" counts
    dims, horizon = model.codec.action_dim, model.config.action.horizon
    feats = [[model.encode(o) for o in s] for s in streams]
    tok = model.tokenizer

    def ours(m, steps=None, speculative=False):
        def call(batch, previous):
            drafts = [shifted_draft(p, 1, dims, (steps or horizon) * dims) for p in previous] if speculative else None
            ids, stats = m.decode_ids(batch, steps=steps, drafts=drafts)
            return ids, [dataclasses.asdict(s) for s in stats]

        return call

    methods = [("1. baseline: generate + per-step Python mask, batch 1", lambda b, p: baseline(model, b), 1),
               ("2. vla0 greedy (tokens)", ours(model), 1),
               ("3. vla0 greedy (grammar)", ours(grammar), 1),
               ("4. vla0 speculative (tokens)", ours(model, speculative=True), 1),
               ("5. one-step k = 1 (greedy)", ours(model, steps=1), 1),
               ("6a. batched speculative, 4 streams", ours(model, speculative=True), 4),
               ("6b. batched speculative, 16 streams", ours(model, speculative=True), 16)]  # fmt: skip
    methods = [m for m in methods if m[2] <= len(streams)]
    acc = {name: {"ms": 0.0, "chunks": 0, **dict.fromkeys(summed, 0), "texts": {}} for name, _, _ in methods}
    previous = {name: [None] * len(streams) for name, _, _ in methods}
    for t in range(min(len(s) for s in streams)):
        for name, call, width in methods:
            groups = [[i] for i in range(single)] if width == 1 else [list(range(width))]
            for rows in groups:
                batch = model.collate([feats[i][t] for i in rows], padding_side="left")
                start = time.perf_counter()
                ids, stats = call(batch, [previous[name][i] for i in rows])
                a = acc[name]
                a["ms"] += 1000 * (time.perf_counter() - start)
                for i, row, s in zip(rows, ids, stats):
                    previous[name][i] = tok.decode(row, skip_special_tokens=True)
                    a["texts"][(i, t)] = previous[name][i]
                    a["chunks"] += 1
                    for k in summed:
                        a[k] += s[k]
    reference = acc[methods[1][0]]["texts"]  # vla0 greedy (tokens)
    for name, _, _ in methods:
        texts = acc[name]["texts"]
        same = [texts[k] == reference[k] for k in texts if k in reference]
        full_tokens = "grammar" not in name and "one-step" not in name
        acc[name]["agree"] = f"{sum(same)}/{len(same)}" if full_tokens and same else "-"
    return [{"method": name, **acc[name]} for name, _, _ in methods]


def table(rows: list[dict], title: str) -> str:
    base = rows[0]["ms"] / rows[0]["chunks"]
    lines = [f"{title}\n", "| method | ms / chunk | vs baseline | forwards / chunk | generated tokens / chunk | "
             "accepted draft tokens / chunk | forwards / generated | same text as 2 |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        n = r["chunks"]
        ms = r["ms"] / n
        lines.append(f"| {r['method']} | {ms:.0f} | {base / ms:.1f}x | {r['forward_passes'] / n:.1f} | "
                     f"{r['generated_tokens'] / n:.1f} | {r['accepted_draft_tokens'] / n:.1f} | "
                     f"{100 * r['forward_passes'] / max(r['generated_tokens'], 1):.0f}% | {r['agree']} |")  # fmt: skip
    return "\n".join(lines)


def grammar_twin(model):
    import dataclasses

    from vla0.model.vlm import VLA0Model

    return VLA0Model(model.vlm, model.processor, dataclasses.replace(model.config, constraint="grammar"))


def part_a(args) -> str:
    from vla0.config import ActionConfig, PolicyConfig
    from vla0.model.vlm import VLA0Model
    from vla0.recipe.images import ImageConfig
    from vla0.testing.tiny import TinyModelConfig, make_tiny_model

    folder = make_tiny_model(Path(tempfile.mkdtemp()) / "tiny", TinyModelConfig())
    cfg = PolicyConfig(model=str(folder), action=ActionConfig(8, 1000, [-1.0] * 7, [1.0] * 7),
                       images=ImageConfig(cameras=["image", "wrist_image"], size=224))  # fmt: skip
    model = VLA0Model.from_pretrained(str(folder), cfg)
    model.vlm.eval()
    rng = np.random.default_rng(0)

    def obs():
        return {"images": {c: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for c in ("image", "wrist_image")},
                "instruction": "put the black bowl on the plate"}  # fmt: skip

    streams = [[obs() for _ in range(args.random_steps)] for _ in range(16 if args.batched else 1)]
    rows = run_methods(model, grammar_twin(model), streams, single=1)
    return table(rows, f"(a) tiny random Qwen2.5-VL, real vocabulary, LIBERO shapes; {args.random_steps} chunks "
                       "of random observations per stream")  # fmt: skip


def part_b(args) -> str:
    from vla0.keys import IMAGES, INSTRUCTION
    from vla0.policy.local import Policy
    from vla0.recipe.ensemble import EnsembleConfig
    from vla0.sim import metaworld as mw

    ensemble = EnsembleConfig(mode="v1", execute_steps=1, max_chunks=8)
    greedy = Policy.from_pretrained(args.policy, ensemble=ensemble, device="cpu")
    spec = Policy(greedy.model, ensemble, decode="speculative")
    tasks = args.tasks.split(",") if args.tasks else ["button-press-topdown-v3", "drawer-open-v3"]
    size = greedy.config.images.camera_shape[0] if greedy.config.images.camera_shape else mw.DEFAULT_IMAGE_SIZE
    streams, steps, identical, wins, ratios = [], 0, True, 0, []
    for e in range(args.episodes):
        task, seed = tasks[e % len(tasks)], mw.EVAL_SEED_START + e // len(tasks)
        kept = []
        with mw.MetaWorldEnv(task, seed, image_size=size, cameras=mw.camera_names(greedy.cameras)) as env:
            greedy.reset(), spec.reset()
            obs = env.reset()
            for step in range(args.max_steps):
                before = spec.forward_passes, spec.generated_tokens
                a, b = greedy.act(obs), spec.act(obs)
                if step:  # the first call of an episode has no previous chunk: plain greedy, 100%
                    ratios.append((spec.forward_passes - before[0]) / (spec.generated_tokens - before[1]))
                identical &= np.array_equal(a, b) and greedy.previous_text == spec.previous_text  # this step's text
                steps += 1
                if len(kept) < args.timing_steps:
                    kept.append({IMAGES: obs[IMAGES], INSTRUCTION: obs[INSTRUCTION]})
                obs, success = env.step(a)
                if success:
                    wins += 1
                    break
        streams.append(kept)
        print(f"episode {e + 1}/{args.episodes} {task} seed {seed}: {'success' if success else 'failure'}, "
              f"identical so far: {identical}", flush=True)  # fmt: skip
    length = min(len(s) for s in streams[:16])
    rows = run_methods(greedy.model, grammar_twin(greedy.model), [s[:length] for s in streams[:16]],
                       single=min(args.single_streams, len(streams)))  # fmt: skip
    summary = (f"greedy vs speculative in lockstep: {args.episodes} episodes ({', '.join(tasks)}), {steps} steps, "
               f"{'identical actions and texts on every step' if identical else 'ACTIONS DIFFERED'}; "
               f"greedy succeeded in {wins}/{args.episodes}. Speculative forwards / generated tokens per drafted chunk "
               "(every call but an episode's first): "
               f"median {100 * np.median(ratios):.0f}%, 90th percentile {100 * np.percentile(ratios, 90):.0f}%, "
               f"worst {100 * max(ratios):.0f}%, overall {100 * spec.forward_passes / spec.generated_tokens:.0f}%.")
    return table(rows, f"(b) {args.policy}, held-out Meta-World episodes, ensembling every step; {length} steps "
                       f"per stream\n\n{summary}")  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", default=None, help="a trained Meta-World checkpoint for (b) (e.g. the quickstart's)")
    ap.add_argument("--tasks", default=None, help="comma-separated tasks for (b) (default: the quickstart's two)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes of (b), greedy vs speculative in lockstep")
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--timing-steps", type=int, default=30, help="observations per episode every method decodes")
    ap.add_argument("--single-streams", type=int, default=2, help="streams the batch-1 methods decode in (b)")
    ap.add_argument("--random-steps", type=int, default=6, help="chunks per stream in (a)")
    ap.add_argument("--no-batched", dest="batched", action="store_false", help="(a) without the batched rows")
    ap.add_argument("--skip-a", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), CPU", flush=True)
    if not args.skip_a:
        print(part_a(args) + "\n", flush=True)
    if args.policy:
        print(part_b(args), flush=True)


if __name__ == "__main__":
    main()
