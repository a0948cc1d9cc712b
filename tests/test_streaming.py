"""Streaming (vla0.policy.background, Policy(streaming=True), Policy.stream): act returns as soon as
its action is decoded and the rest of the chunk decodes in a worker thread. The actions, texts and
counters equal the policy's without streaming over a trained episode (greedy and speculative,
ensembling on and off); a reset during the background decode cancels it and a new observation
waits for it, neither mixing it into the next chunk; its error reaches the next call as one line.
The parts: every streamed row is a row of the final chunk, the codec reads a text's beginning as
the first rows of the whole, and the ensembler's preview is add's first action to the bit."""

import contextlib
import time

import numpy as np
import pytest
from conftest import TRAJECTORY

from vla0.errors import UserError
from vla0.model.stats import DECODE_COUNTERS
from vla0.policy.background import DecodeFailed
from vla0.policy.local import Policy
from vla0.recipe.codec import ActionCodec
from vla0.recipe.ensemble import MODES, ActionEnsembler, EnsembleConfig

H, D, BINS, EPISODE = TRAJECTORY


def run_episode(model, episode, streaming, decode="greedy", **ensemble):
    """The episode's actions, the text each act's chunk drafts the next from, and the policy."""
    policy = Policy(model, EnsembleConfig(**ensemble), decode=decode, streaming=streaming)
    policy.reset()
    actions, texts = [], []
    for obs in episode:
        actions.append(policy.act(obs))
        texts.append(policy.previous_text)
    return actions, texts, policy


def counts(policy) -> dict:
    return {n: getattr(policy, n) for n in ("chunks", "repaired_calls", "failed_calls", *DECODE_COUNTERS)}


@contextlib.contextmanager
def every_forward(model, hook):
    """``hook()`` before every forward of the model (the decode loop embeds the fed tokens once per forward)."""
    handle = model.vlm.get_input_embeddings().register_forward_pre_hook(lambda module, args: hook())
    try:
        yield
    finally:
        handle.remove()


def slowly(model, seconds=0.01):
    """Forwards slow enough that a chunk is still decoding when the test looks."""
    return every_forward(model, lambda: time.sleep(seconds))


def decoding(policy) -> bool:
    """A chunk is decoding in the background, some of its timesteps still to come."""
    pending = policy._pending
    return pending is not None and pending[0].running and pending[0].ready < H


@pytest.mark.parametrize("decode", ["greedy", "speculative"])
@pytest.mark.parametrize(
    "ensemble", [dict(mode="v1", execute_steps=1), dict(mode="act", execute_steps=2), dict(mode="none", execute_steps=1),
                 dict(mode="none", execute_steps=H)], ids=["v1-1", "act-2", "none-1", "none-H"])  # fmt: skip
def test_streaming_acts_exactly_as_without_over_a_trained_episode(trained, decode, ensemble):
    model, episode = trained
    episode = episode + episode[::-1]  # 16 steps: the ensembles fill up
    plain, plain_texts, before = run_episode(model, episode, False, decode, **ensemble)
    streamed, texts, policy = run_episode(model, episode, True, decode, **ensemble)
    assert all(a.tobytes() == b.tobytes() for a, b in zip(streamed, plain))  # to the bit
    assert texts == plain_texts and counts(policy) == counts(before)
    assert policy.chunks == len(episode) // ensemble["execute_steps"]
    if decode == "speculative":
        assert policy.accepted_draft_tokens > 0  # drafted from the whole previous chunk


def test_act_returns_while_the_rest_of_the_chunk_decodes(trained):
    model, episode = trained
    plain, _, _ = run_episode(model, episode[:3], False, mode="v1")
    policy = Policy(model, EnsembleConfig(mode="v1"), streaming=True)
    with slowly(model):
        for obs, expected in zip(episode[:3], plain):
            action = policy.act(obs)
            assert decoding(policy)  # the action came back first
            assert action.tobytes() == expected.tobytes()
    assert policy.chunks == 3 and not decoding(policy)  # reading a counter waited for the last chunk
    assert policy.with_ensemble(mode="none").streaming and not Policy(model).streaming  # opt-in


def test_a_new_observation_or_predict_chunk_during_the_background_decode_waits_for_it(trained):
    model, episode = trained
    reference = Policy(model, decode="speculative")
    expected = [reference.act(episode[0]), reference.act(episode[1]), reference.predict_chunk(episode[2])]
    policy = Policy(model, decode="speculative", streaming=True)
    with slowly(model):
        first = policy.act(episode[0])
        assert decoding(policy)
        second = policy.act(episode[1])  # the next chunk is drafted from the whole first one
        assert decoding(policy)
        chunk = policy.predict_chunk(episode[2])
    assert [first.tobytes(), second.tobytes(), chunk.tobytes()] == [e.tobytes() for e in expected]
    assert policy.previous_text == reference.previous_text and counts(policy) == counts(reference)
    assert policy.accepted_draft_tokens > 0


def test_reset_during_the_background_decode_cancels_it(trained):
    model, episode = trained
    fresh = Policy(model, decode="speculative")
    expected = fresh.act(episode[3])
    policy = Policy(model, decode="speculative", streaming=True)
    with slowly(model):
        policy.act(episode[0])
        job = policy._pending[0]
        assert decoding(policy)
        policy.reset()
    assert not job.running and job.ready < H  # stopped, not finished
    assert policy.chunks == 0 and policy.previous_text is None  # nothing of it was kept
    action = policy.act(episode[3])  # a new episode: no draft from the cancelled chunk
    assert action.tobytes() == expected.tobytes() and counts(policy) == counts(fresh)
    assert policy.accepted_draft_tokens == 0


def test_stream_yields_each_action_of_the_chunk_as_it_is_decoded(trained):
    model, episode = trained
    reference = Policy(model)
    chunk, text = reference.predict_chunk(episode[4]), reference.previous_text
    first_two = reference.predict_chunk(episode[4], steps=2)
    policy = Policy(model)  # stream does not need streaming=True: that is act's
    with slowly(model):
        rows = []
        for action in policy.stream(episode[4]):
            rows.append(action)
            assert action.shape == (D,)
            if len(rows) == 1:
                assert decoding(policy)
    assert np.stack(rows).tobytes() == chunk.tobytes() and policy.previous_text == text
    assert np.stack(list(policy.stream(episode[4], steps=2))).tobytes() == first_two.tobytes()
    with slowly(model):
        next(iter(policy.stream(episode[5])))  # left early: the rest decodes, and the next call waits for it
        assert decoding(policy)
    assert policy.predict_chunk(episode[5]).tobytes() == reference.predict_chunk(episode[5]).tobytes()
    with pytest.raises(UserError, match="steps must be in 1..4"):
        list(policy.stream(episode[0], steps=5))


def test_an_error_in_the_background_decode_reaches_the_next_call_as_one_line(trained):
    model, episode = trained
    expected = Policy(model, EnsembleConfig(mode="v1")).act(episode[0])
    policy = Policy(model, EnsembleConfig(mode="v1"), streaming=True)

    latest = {}  # the chunk decoding: the next act stops waiting for it before it is finished

    def fail_once_the_first_action_is_out():
        if policy._pending is not None:
            latest["job"] = policy._pending[0]
        if "job" in latest and latest["job"].ready >= 1:
            raise RuntimeError("the device fell over\nwhile decoding")

    with every_forward(model, fail_once_the_first_action_is_out):
        assert policy.act(episode[0]).tobytes() == expected.tobytes()  # out before the error
        with pytest.raises(DecodeFailed) as failed:
            policy.act(episode[1])
    assert str(failed.value) == "decoding the chunk failed: RuntimeError: the device fell over while decoding"
    assert isinstance(failed.value.__cause__, RuntimeError)
    policy.act(episode[1])  # the policy goes on: the failed chunk is dropped, the next one decodes

    def fail_at_once():
        raise RuntimeError("no memory")

    with every_forward(model, fail_at_once):  # before the first action: the act itself raises
        with pytest.raises(DecodeFailed, match="^decoding the chunk failed: RuntimeError: no memory$"):
            policy.act(episode[2])
    assert policy._pending is None
    with every_forward(model, fail_once_the_first_action_is_out):  # reset: the error is raised, after the reset
        policy.act(episode[3])
        while latest["job"].running:
            time.sleep(0.01)
        with pytest.raises(DecodeFailed, match="fell over"):
            policy.reset()
    assert policy.previous_text is None and policy._pending is None and not policy.ensembler.chunks


@pytest.mark.parametrize("decode", ["greedy", "speculative"])
@pytest.mark.parametrize("constraint", ["tokens", "grammar"])
def test_every_streamed_row_is_a_row_of_the_final_chunk(trained, decode, constraint):
    import dataclasses

    from vla0.model.vlm import VLA0Model

    model, episode = trained
    model = VLA0Model(model.vlm, model.processor, dataclasses.replace(model.config, constraint=constraint))
    previous = model.predict_chunks([episode[1]])[0].text
    heard = []
    (pred,) = model.predict_chunks([episode[2]], decode=decode, previous=[(previous, 1)],
                                   on_steps=lambda i, rows: heard.append((i, rows)))  # fmt: skip
    assert [i for i, _ in heard] == [0] * len(heard) and heard
    sizes = [len(rows) for _, rows in heard]
    assert sizes == sorted(set(sizes)) and sizes[-1] == H  # more each time, up to the whole chunk
    assert all(rows.tobytes() == pred.decoded.actions[: len(rows)].tobytes() for _, rows in heard)
    if decode == "speculative":
        assert pred.stats.accepted_draft_tokens > 0


def test_the_codec_reads_a_texts_beginning_as_the_first_rows_of_the_whole():
    codec = ActionCodec([-1.0, 0.0, -2.0], [1.0, 5.0, 2.0], bins=100)
    text = "12 100 3 1234 0 7 56 56 56 9"  # 1234: clamped to 100; the last step is incomplete
    whole = codec.decode(text, horizon=4)
    assert "clamped" in whole.repairs and "padded" in whole.repairs
    numbers = text.split()
    for n in range(len(numbers) + 1):
        rows = codec.whole_steps(" ".join(numbers[:n]))
        assert rows.shape == (n // 3, 3) and rows.tobytes() == whole.actions[: n // 3].tobytes()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("execute_steps", [1, 3])
def test_the_ensemblers_preview_is_adds_first_actions_to_the_bit(mode, execute_steps):
    rng = np.random.default_rng(0)
    ensembler = ActionEnsembler(EnsembleConfig(mode=mode, execute_steps=execute_steps, max_chunks=3))
    for _ in range(6):
        chunk = rng.uniform(-1, 1, (5, 4))
        previews = [ensembler.preview(chunk[:k]) for k in (1, execute_steps)]
        actions = ensembler.add(chunk)
        assert actions.shape == (execute_steps, 4)
        assert all(p.tobytes() == actions[: len(p)].tobytes() for p in previews)
    with pytest.raises(ValueError, match="dims"):
        ensembler.preview(chunk[:1, :3])
