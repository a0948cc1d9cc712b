"""vla0.model.decode: greedy equals transformers' generate token for token (real and small vocabulary,
batched and left-padded), the number grammar accepts exactly the codec's canonical text and
never leaves anything to repair, speculative decoding from the previous chunk gives greedy's
output over a trained policy's episode with fewer forwards, batched equals one by one, and
one-step decoding generates only the first timesteps."""

import copy
import dataclasses
import re

import numpy as np
import pytest
from conftest import TRAJECTORY, left_padded_observations, make_policy_config

from vla0.errors import UserError
from vla0.model.decode import (
    ActionTokens,
    NumberGrammar,
    TextState,
    draft_tokens,
    make_constraint,
    shifted_draft,
)
from vla0.model.vlm import AllowedTokens, VLA0Model
from vla0.policy.local import Policy
from vla0.recipe.ensemble import EnsembleConfig

H, D, BINS, EPISODE = TRAJECTORY  # the trained policy's chunk: 12 numbers; 8 observations


def reference_generate(model: VLA0Model, batch: dict, max_new: int) -> list[list[int]]:
    """What vla0 decoded with before vla0.model.decode: transformers' generate with a token mask."""
    batch = model._to_device(copy.deepcopy(batch))
    batch.pop("labels", None)
    out = model.vlm.generate(**batch, logits_processor=[AllowedTokens(model.chat.allowed_ids)], do_sample=False,
                             num_beams=1, max_new_tokens=max_new, eos_token_id=model.chat.end_of_turn_id,
                             pad_token_id=model.chat.pad_id, temperature=None, top_p=None, top_k=None)  # fmt: skip
    eot = model.chat.end_of_turn_id
    new = out[:, batch["input_ids"].shape[1] :].tolist()
    return [row[: row.index(eot)] if eot in row else row for row in new]


# The decode loop never looks at which ids the digits have: the small vocabulary in the fast suite,
# the real Qwen vocabulary (151,936 output rows, its own digit ids) in the whole suite.
@pytest.fixture(scope="module", params=["small_vocab", pytest.param("real_vocab", marks=pytest.mark.slow)])
def untrained(request, tiny_model_dir):
    real = request.param == "real_vocab"
    folder = request.getfixturevalue("qwen_model_dir") if real else tiny_model_dir
    cfg = make_policy_config(folder, horizon=2, dims=3, bins=BINS)
    # the real vocabulary: the session's model, at the 56 px every user of it pins
    model = VLA0Model(*request.getfixturevalue("qwen_vlm"), cfg) if real else VLA0Model.from_pretrained(str(folder), cfg)
    model.vlm.eval()
    return model


# ---------------------------------------------------------------- greedy == generate


def test_greedy_tokens_is_generate_token_for_token(untrained):
    """Alone and in a left-padded batch, with the real Qwen vocabulary and a small one."""
    model = untrained
    obs = left_padded_observations(1, 3)
    max_new = model.codec.max_text_tokens(2) + len(model.chat.end_ids)
    for group in ([obs[0]], obs):
        batch = model.collate([model.encode(o) for o in group], padding_side="left")
        ours = model.generate_ids(copy.deepcopy(batch))
        assert ours == reference_generate(model, batch, max_new)
        assert all(len(r) == max_new for r in ours)  # untrained: never ends its turn, runs to the limit
    batch = model.collate([model.encode(o) for o in obs], padding_side="left")
    assert model.generate_ids(copy.deepcopy(batch), use_cache=False) == model.generate_ids(batch)


def test_a_repetition_penalty_in_the_generation_config_applies_as_generate_applies_it(untrained):
    """Qwen's Instruct models ship repetition_penalty 1.05; generate applied it to vla0's (and the
    authors') greedy decoding, so the decode loop does too: prompt tokens count, padding does not."""
    model = untrained
    batch = model.collate([model.encode(o) for o in left_padded_observations(3, 3)], padding_side="left")
    plain = model.generate_ids(copy.deepcopy(batch))
    model.vlm.generation_config.repetition_penalty = 50.0  # large enough to change an untrained model's text
    try:
        penalised = model.generate_ids(copy.deepcopy(batch))
        assert penalised == reference_generate(model, batch, len(plain[0])) and penalised != plain
        speculative, _ = model.decode_ids(copy.deepcopy(batch), drafts=[model.tokenizer.decode(r).split() for r in
                                                                         penalised])  # fmt: skip
        assert speculative == penalised
    finally:
        model.vlm.generation_config.repetition_penalty = None
    model.vlm.generation_config.no_repeat_ngram_size = 3
    try:
        with pytest.raises(UserError, match=re.escape("generation_config.json sets no_repeat_ngram_size=3, which "
                                                      "changes greedy decoding and vla0 does not apply")):  # fmt: skip
            model.generate_ids(copy.deepcopy(batch))
    finally:
        model.vlm.generation_config.no_repeat_ngram_size = None


def test_grammar_never_repairs_where_tokens_always_does(untrained):
    tokens = untrained
    grammar = VLA0Model(tokens.vlm, tokens.processor, dataclasses.replace(tokens.config, constraint="grammar"))
    obs = left_padded_observations(2, 3)
    free, _ = tokens.predict(obs)
    assert all(r.repaired for r in free)  # an untrained model writes no valid chunk
    results, texts = grammar.predict(obs)
    numbers = "(0|[1-9][0-9]*)"
    for r, text in zip(results, texts):
        assert re.fullmatch(f"{numbers}( {numbers}){{5}}", text), text  # H*D = 6 numbers, single spaces
        assert r.repairs == [] and all(0 <= int(n) <= BINS for n in text.split())


def test_grammar_accepts_exactly_the_codec_text():
    """Every token string the grammar allows, enumerated: exactly "a b" for a, b in 0..B."""
    vocab = ActionTokens(digits=tuple(range(10, 20)), space=5, end=99)
    grammar = NumberGrammar(vocab, numbers=2, bins=20)
    chars = {t: c for t, c in zip(vocab.digits, "0123456789")} | {vocab.space: " "}
    found, stack = set(), [(TextState(), "")]
    while stack:
        state, text = stack.pop()
        for token, ok in zip(grammar.ids, grammar.allowed(state)):
            if not ok:
                continue
            if token == vocab.end:
                found.add(text)
            else:
                stack.append((state.after(token, vocab), text + chars[token]))
    assert found == {f"{a} {b}" for a in range(21) for b in range(21)}


def test_drafts_align_by_numbers_not_tokens():
    vocab = ActionTokens(digits=tuple(range(10)), space=10, end=11)
    # previous chunk of 3 steps x 2 dims, shifted one step; its last step repeats to fill 3 steps
    assert shifted_draft("1 2 30 40 500 6", 1, 2, 6) == ["30", "40", "500", "6", "500", "6"]
    assert shifted_draft("1 2 3", 2, 2, 4) == ["1", "2", "1", "2"]  # a partial step is dropped
    assert shifted_draft("1 x 3", 1, 1, 2) == [] and shifted_draft(None, 1, 2, 4) == []
    draft = ["30", "40", "500"]
    enc = vocab.encode
    assert draft_tokens(TextState(), draft, vocab, 3, 3) == enc("30 40 500") + [11]
    # greedy wrote "4" where the draft had "30": the number's remaining digit by position, then the rest
    assert draft_tokens(TextState(0, "4"), draft, vocab, 3, 3) == enc("0 40 500") + [11]
    assert draft_tokens(TextState(1, "405"), draft, vocab, 3, 3) == enc(" 500") + [11]  # longer: ends here
    assert draft_tokens(TextState(1, ""), draft, vocab, 6, 2) == enc("40 ")  # one-step: stop after 2 numbers
    assert draft_tokens(TextState(3, ""), draft, vocab, 6, 6) == []  # the draft ran out


# ---------------------------------------------------------------- speculative == greedy


def run_episode(model, episode, decode, **ensemble):
    policy = Policy(model, EnsembleConfig(**{"mode": "v1", "execute_steps": 1, **ensemble}), decode=decode)
    policy.reset()
    actions, texts = [], []
    for obs in episode:
        actions.append(policy.act(obs))
        texts.append(policy.previous_text)  # the text of the chunk this act ensembled
    return policy, actions, texts


@pytest.mark.parametrize("execute_steps", [1, 2])
def test_speculative_is_greedy_over_a_trained_episode(trained, execute_steps):
    model, episode = trained
    greedy, g_actions, g_texts = run_episode(model, episode, "greedy", execute_steps=execute_steps)
    spec, s_actions, s_texts = run_episode(model, episode, "speculative", execute_steps=execute_steps)
    assert s_texts == g_texts and all(np.array_equal(a, b) for a, b in zip(s_actions, g_actions))
    assert greedy.forward_passes == greedy.generated_tokens and greedy.accepted_draft_tokens == 0
    assert spec.generated_tokens == greedy.generated_tokens and spec.model_calls == greedy.model_calls
    assert spec.accepted_draft_tokens > 0 and spec.forward_passes < spec.generated_tokens


def test_speculative_without_a_previous_chunk_is_plain_greedy(trained):
    model, episode = trained
    policy = Policy(model, decode="speculative")
    policy.predict_chunk(episode[0])
    assert policy.accepted_draft_tokens == 0 and policy.forward_passes == policy.generated_tokens
    policy.predict_chunk(episode[1])
    assert policy.accepted_draft_tokens > 0
    policy.reset()  # a new episode: no draft again
    before = policy.forward_passes, policy.generated_tokens
    policy.predict_chunk(episode[0])
    assert policy.forward_passes - before[0] == policy.generated_tokens - before[1]


def test_batched_speculative_equals_one_by_one(trained):
    """Each row its own draft (good, bad, none) and acceptance; rows end at different times."""
    model, episode = trained
    obs = [episode[3], episode[5], episode[1], episode[6]]
    texts = [p.text for p in model.predict_chunks([episode[2], episode[4], episode[0], episode[5]])]
    previous = [(texts[0], 1), (texts[1], 1), (None, 1), ("99 98 97 " * 4, 1)]
    batched = model.predict_chunks(obs, decode="speculative", previous=previous)
    alone = [model.predict_chunks([o], decode="speculative", previous=[p])[0] for o, p in zip(obs, previous)]
    greedy = model.predict_chunks(obs)
    assert [p.text for p in batched] == [p.text for p in alone] == [p.text for p in greedy]
    assert [p.stats for p in batched] == [p.stats for p in alone]
    assert batched[0].stats.accepted_draft_tokens > 0 and batched[2].stats.accepted_draft_tokens == 0
    steps = model.predict_chunks(obs, steps=1, decode="speculative", previous=previous)  # one step, batched
    assert [p.decoded.integers.tolist() for p in steps] == [p.decoded.integers[:1].tolist() for p in greedy]


def test_one_step_generates_only_the_first_timesteps(trained):
    model, episode = trained
    full = Policy(model)
    chunk = full.predict_chunk(episode[2])
    one = Policy(model, EnsembleConfig(mode="none", execute_steps=1))
    first = one.predict_chunk(episode[2], steps=1)
    assert first.shape == (1, D) and np.array_equal(first, chunk[:1])
    assert one.generated_tokens < full.generated_tokens / 2
    one.reset()
    one.act(episode[2])  # no ensembling, execute_steps 1 < H: act asks for one timestep
    assert one.previous_text == " ".join(full.previous_text.split()[:D])  # D numbers: one timestep
    grammar = VLA0Model(model.vlm, model.processor, dataclasses.replace(model.config, constraint="grammar"))
    assert grammar.predict_chunks([episode[2]], steps=2)[0].text == " ".join(full.previous_text.split()[: 2 * D])
    with pytest.raises(UserError, match="steps must be in 1..4"):
        model.predict_chunks([episode[2]], steps=5)


def test_constraint_is_saved_with_the_checkpoint_and_old_ones_load_as_tokens(trained, tmp_path):
    from vla0.config import PolicyConfig

    model, episode = trained
    old = model.config.to_dict()
    old.pop("constraint")
    assert PolicyConfig.from_dict(old).constraint == "tokens"
    with pytest.raises(UserError, match="constraint must be one of tokens, grammar; got 'regex'"):
        PolicyConfig.from_dict({**old, "constraint": "regex"})
    model.save_pretrained(tmp_path / "ckpt")
    policy = Policy.from_pretrained(tmp_path / "ckpt", device="cpu", decode="speculative", constraint="grammar")
    assert policy.config.constraint == "grammar" and policy.decode == "speculative"
    assert PolicyConfig.load(tmp_path / "ckpt").constraint == "tokens"
    for bad, line in ((dict(decode="beam"), "decode must be one of greedy, speculative; got 'beam'"),
                      (dict(constraint="x"), "constraint must be one of tokens, grammar; got 'x'")):  # fmt: skip
        with pytest.raises(UserError, match=re.escape(line)):
            Policy.from_pretrained(tmp_path / "ckpt", device="cpu", **bad)
    with pytest.raises(UserError, match="constraint must be one of"):
        make_constraint("x", ActionTokens.from_chat(model.chat), 4, 10)
    from argparse import Namespace

    from vla0.cli.loading import load_checkpoint

    flags = Namespace(ensemble=None, execute_steps=None, max_chunks=None, decode="speculative", constraint=None)
    policy, identity = load_checkpoint(tmp_path / "ckpt", flags, device="cpu")
    assert policy.decode == "speculative" and "constraint" not in identity  # decoding changes no action
    policy, grammar = load_checkpoint(tmp_path / "ckpt", Namespace(**{**vars(flags), "constraint": "grammar"}))
    assert policy.config.constraint == "grammar" and grammar == {**identity, "constraint": "grammar"}


class EpisodeSim:
    """Plays the trained episode's observations in order (a simulator stand-in for the runner)."""

    fps = 10

    def __init__(self, episode):
        self.episode = episode

    def make_env(self, item):
        return type("Env", (), {"close": lambda self: None})()

    def play(self, env, policy, item, on_step, frames):
        policy.reset()
        actions = [policy.act(obs) for obs in self.episode]
        return False, len(actions), {"action_sum": float(np.sum(actions))}

    def video_name(self, item, success):
        return "x.mp4"


def test_episode_records_carry_the_decode_statistics(trained, tmp_path):
    from vla0.sim.runner import WorkItem, run_episodes

    model, episode = trained
    items = [WorkItem("s", "t", e, e, EPISODE, "env") for e in range(2)]
    records = {}
    for decode in ("greedy", "speculative"):
        policy = Policy(model, EnsembleConfig(mode="v1", execute_steps=1), decode=decode)
        results = run_episodes(EpisodeSim(episode), policy, items, tmp_path / decode, {"policy": decode},
                               what="vla0 eval test", progress=False)  # fmt: skip
        records[decode] = [r.extra for r in results]
    for g, s in zip(records["greedy"], records["speculative"]):
        assert g["action_sum"] == s["action_sum"] and g["model_calls"] == s["model_calls"] == EPISODE
        assert g["generated_tokens"] == s["generated_tokens"] == g["forward_passes"] > s["forward_passes"]
        assert g["accepted_draft_tokens"] == 0 < s["accepted_draft_tokens"] and s["calls"] == EPISODE


def test_decode_flags_of_the_eval_commands(capsys, tmp_path):
    import argparse

    from vla0 import cli
    from vla0.cli.eval_flags import add_decode_flags
    from vla0.config import CONSTRAINTS
    from vla0.model.decode import DECODES

    p = argparse.ArgumentParser()
    add_decode_flags(p)
    choices = {a.dest: tuple(a.choices) for a in p._actions if a.choices}
    assert choices == {"decode": DECODES, "constraint": CONSTRAINTS}
    defaults = {"decode": "greedy", "constraint": None, "compile": False}  # constraint: the checkpoint's
    assert vars(p.parse_args([])) == defaults and p.parse_args(["--compile"]).compile
    for argv in (["eval", "metaworld", "--policy", "zero", "--tasks", "reach-v3", "--episodes", "1"],
                 ["eval", "libero", "--policy", "zero"]):  # fmt: skip
        with pytest.raises(SystemExit) as e:
            cli.main([*argv, "--out", str(tmp_path), "--decode", "beam"])
        assert e.value.code == 2 and "--decode: invalid choice: 'beam'" in capsys.readouterr().err
