"""``predict_chunks`` returns one ``ChunkResult`` per row (the chunk, its text, what decoding it
cost, the codec's repairs), and every batched caller takes the text and the counters from that
return value: the episode streams (``refill``), vectorised evaluation and ``vla0 serve``. A
policy of its own that keeps no ``last_*`` attributes works through all three. ``Policy.chunks``
counts the chunks; ``calls`` (and the old ``last_*`` names) still read, with a DeprecationWarning."""

import asyncio
import dataclasses
import warnings

import numpy as np
import pytest
from conftest import random_sample

from vla0.keys import SCHEMA_VERSION
from vla0.model import decode, stats
from vla0.model.stats import DECODE_COUNTERS, DecodeStats
from vla0.policy.stream import ChunkResult, EpisodeStream, as_result, refill
from vla0.recipe.codec import NO_ACTION, DecodeResult
from vla0.recipe.ensemble import ActionEnsembler, EnsembleConfig
from vla0.serve.client import PolicyClient
from vla0.serve.server import PolicyServer, ServerThread
from vla0.sim import counters as sim_counters
from vla0.sim import vectorised

H, D = 2, 3
ENSEMBLE = EnsembleConfig(mode="none", execute_steps=H)  # a new chunk every H acts


class RowPolicy:
    """A model policy of its own: ``predict_chunks`` returns ``ChunkResult``s and nothing is kept on
    the policy about the last call (no ``last_*`` attributes). Row n (from 1) writes the text
    ``"row n"``, costs n generated tokens, and every odd row's text needed a repair; row 3 failed."""

    def __init__(self):
        self.ensembler = ActionEnsembler(ENSEMBLE)
        self.metadata = {"schema": SCHEMA_VERSION, "horizon": H, "action_dim": D, "cameras": ["image", "wrist_image"],
                         "use_state": False, "state_dim": None}  # fmt: skip
        self.rows = 0
        self.previous: list = []  # the previous= of every call

    def act_steps(self):
        return None

    def act(self, obs):  # what is_model_policy looks for; never called here
        raise AssertionError("the batched callers act through their own streams")

    def predict_chunks(self, observations, steps=None, previous=None):
        self.previous.append(list(previous))
        out = []
        for _ in observations:
            self.rows += 1
            n = self.rows
            actions = np.full((H, D), float(n))
            repairs = [NO_ACTION] if n == 3 else ["clipped"] if n % 2 else []
            decoded = DecodeResult(actions, np.zeros((H, D), dtype=np.int64), repairs)
            out.append(ChunkResult(actions, f"row {n}", DecodeStats(1, n, n, 0), decoded))
        return out


def observations(n):
    rng = np.random.default_rng(0)
    return [random_sample(rng, with_actions=False) for _ in range(n)]


def test_decode_counters_are_the_fields_of_decode_stats():
    assert DECODE_COUNTERS == tuple(f.name for f in dataclasses.fields(DecodeStats))
    assert DECODE_COUNTERS == ("model_calls", "generated_tokens", "forward_passes", "accepted_draft_tokens")
    assert decode.DECODE_COUNTERS is stats.DECODE_COUNTERS and decode.DecodeStats is DecodeStats
    assert sim_counters.POLICY_COUNTERS == (*sim_counters.CHUNK_COUNTERS, *DECODE_COUNTERS)


def test_a_chunk_result_reads_as_its_chunk():
    actions = np.arange(6.0).reshape(H, D)
    result = ChunkResult(actions, "0 1 2 3 4 5", DecodeStats(1, 7, 7, 0))
    np.testing.assert_array_equal(np.asarray(result), actions)
    assert np.asarray(result, dtype=np.float32).dtype == np.float32
    assert np.stack([result, result]).shape == (2, H, D)  # what callers of the old list of arrays did
    assert not result.repaired and not result.failed  # no codec reading: nothing repaired
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.text = "other"
    bare = as_result(actions)  # a policy of its own may return bare chunks
    assert bare.text is None and bare.stats is None and bare.actions is actions
    assert as_result(result) is result


def test_policy_predict_chunks_returns_one_result_per_row(tiny_model):
    from vla0.policy.local import Policy

    policy = Policy(tiny_model)
    obs = observations(3)
    rows = policy.predict_chunks(obs)
    assert len(rows) == 3 and all(isinstance(r, ChunkResult) for r in rows)
    horizon, dims = tiny_model.config.action.horizon, tiny_model.codec.action_dim
    for r in rows:
        assert r.actions.shape == (horizon, dims) and r.decoded.actions is r.actions
        assert isinstance(r.text, str) and isinstance(r.stats, DecodeStats)
        assert r.stats.model_calls == 1 and r.stats.generated_tokens > 0
        assert (r.repaired, r.failed) == (r.decoded.repaired, r.decoded.failed)
    assert np.stack(rows).shape == (3, horizon, dims)
    # the policy's counters are the sums over the rows; chunks counts rows, not calls
    assert policy.chunks == 3
    assert policy.repaired_calls == sum(r.repaired for r in rows)
    for name in DECODE_COUNTERS:
        assert getattr(policy, name) == sum(getattr(r.stats, name) for r in rows)
    # one-step decoding: a [1, D] chunk and fewer tokens
    (one,) = policy.predict_chunks(obs[:1], steps=1)
    assert one.actions.shape == (1, dims) and one.stats.generated_tokens <= rows[0].stats.generated_tokens
    assert policy.chunks == 4
    # predict_chunk keeps the row's text: it drafts the episode's next chunk
    chunk = policy.predict_chunk(obs[0])
    np.testing.assert_array_equal(chunk, tiny_model.codec.decode(policy.previous_text, horizon).actions)
    assert policy.chunks == 5


def test_calls_and_the_last_names_are_deprecated_aliases(tiny_model):
    from vla0.policy.local import Policy

    policy = Policy(tiny_model)
    rows = policy.predict_chunks(observations(2))
    with pytest.warns(DeprecationWarning, match=r"Policy\.calls .* Policy\.chunks"):
        assert policy.calls == 2
    with pytest.warns(DeprecationWarning, match="Policy.chunks"):
        policy.calls = 0
    assert policy.chunks == 0
    with pytest.warns(DeprecationWarning, match="ChunkResult"):
        assert policy.last_texts == [r.text for r in rows]
    with pytest.warns(DeprecationWarning, match="ChunkResult"):
        assert policy.last_text == rows[-1].text
    with pytest.warns(DeprecationWarning, match="ChunkResult"):
        assert policy.last_stats == [r.stats for r in rows]
    with pytest.warns(DeprecationWarning, match="ChunkResult"):
        assert policy.last_results == [r.decoded for r in rows]
    with pytest.warns(DeprecationWarning, match="ChunkResult"):
        assert policy.last_decode is rows[-1].decoded
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the runner's counters read chunks: no warning
        assert sim_counters.counters(policy)["calls"] == 0


def test_counters_name_chunks_calls_in_the_records():
    class OwnCounters:  # a policy of its own that keeps the records' name
        calls, repaired_calls, generated_tokens = 5, 1, 40

    class Renamed:
        chunks, failed_calls = 3, 2

    assert sim_counters.counters(OwnCounters()) == {"calls": 5, "repaired_calls": 1, "generated_tokens": 40}
    assert sim_counters.counters(Renamed()) == {"calls": 3, "failed_calls": 2}
    result = ChunkResult(np.zeros((H, D)), "x", DecodeStats(1, 9, 4, 5), DecodeResult(np.zeros((H, D)),
                         np.zeros((H, D), dtype=np.int64), ["clipped"]))  # fmt: skip
    assert sim_counters.chunk_counters(result) == {"calls": 1, "repaired_calls": 1, "failed_calls": 0, "model_calls": 1,
                                                   "generated_tokens": 9, "forward_passes": 4,
                                                   "accepted_draft_tokens": 5}  # fmt: skip
    assert sim_counters.chunk_counters(as_result(np.zeros((H, D)))) == {"calls": 1, "repaired_calls": 0,
                                                                       "failed_calls": 0}  # fmt: skip


def test_refill_takes_texts_from_the_returned_rows():
    policy = RowPolicy()
    streams = [EpisodeStream(ENSEMBLE) for _ in range(3)]
    obs = observations(3)
    got = refill(policy, streams, obs)
    assert list(got) == [0, 1, 2] and [r.text for r in got.values()] == ["row 1", "row 2", "row 3"]
    assert [s.previous_text for s in streams] == ["row 1", "row 2", "row 3"]
    for i, s in enumerate(streams):
        np.testing.assert_array_equal(s.act(obs[i]), np.full(D, i + 1.0))
    assert refill(policy, streams, obs) == {}  # each stream has an action queued: no call
    assert len(policy.previous) == 1
    for s in streams:
        s.act(obs[0])
    streams[1].reset()  # only stream 1 starts over: it drafts from nothing
    got = refill(policy, streams, obs)
    assert policy.previous[-1] == [("row 1", H), (None, H), ("row 3", H)]  # each row's own previous text
    assert [s.previous_text for s in streams] == ["row 4", "row 5", "row 6"] and list(got) == [0, 1, 2]


def test_refill_takes_bare_chunks_from_a_policy_of_its_own():
    class Bare(RowPolicy):
        def predict_chunks(self, observations, steps=None, previous=None):
            return [np.asarray(r) for r in super().predict_chunks(observations, steps, previous)]

    streams = [EpisodeStream(ENSEMBLE) for _ in range(2)]
    got = refill(Bare(), streams, observations(2))
    assert [r.text for r in got.values()] == [None, None] and [s.previous_text for s in streams] == [None, None]
    np.testing.assert_array_equal(streams[1].act({}), np.full(D, 2.0))


class _Conn:
    def __init__(self):
        self.sent = []

    def send(self, message):
        self.sent.append(message)


class _Bar:
    def update(self, n):
        pass


def test_vectorised_evaluation_counts_each_episode_from_its_rows():
    policy = RowPolicy()
    assert vectorised.is_model_policy(policy)
    slots = [vectorised._Slot(None, _Conn(), EpisodeStream(ENSEMBLE), None) for _ in range(3)]
    for slot in slots:
        slot.counts = dict.fromkeys(sim_counters.POLICY_COUNTERS, 0)
    for _ in range(2 * H):  # two chunks per env
        for slot, o in zip(slots, observations(3)):
            slot.obs = o
        vectorised._step(policy, slots, _Bar())
    # rows 1-3 are the first chunks, 4-6 the second: env i got rows i + 1 and i + 4
    for i, slot in enumerate(slots):
        rows = (i + 1, i + 4)
        assert slot.counts == {"calls": 2, "repaired_calls": sum(n % 2 for n in rows), "failed_calls": int(3 in rows),
                               "model_calls": 2, "generated_tokens": sum(rows), "forward_passes": sum(rows),
                               "accepted_draft_tokens": 0}  # fmt: skip
        assert [a.tolist() for a in slot.conn.sent] == [[rows[0]] * D] * H + [[rows[1]] * D] * H
        assert slot.stream.previous_text == f"row {rows[1]}"


def test_the_server_takes_texts_and_repairs_from_the_returned_rows():
    policy = RowPolicy()
    server = PolicyServer(policy, max_batch=4)
    streams = [EpisodeStream(ENSEMBLE) for _ in range(2)]
    obs = observations(2)
    replies = []

    async def play():
        worker = asyncio.create_task(server.batcher.run())
        await asyncio.sleep(0)  # the batcher makes its queue
        for _ in range(2 * H):  # both streams' requests reach the batcher together: batches of two
            replies.append(await asyncio.gather(*(server._dispatch(s, "act", {"obs": o})
                                                  for s, o in zip(streams, obs))))  # fmt: skip
        replies.append([await server._dispatch(streams[0], "predict_chunk", {"obs": obs[0]})])
        worker.cancel()

    asyncio.run(play())
    assert dict(server.batcher.batch_sizes) == {2: 2, 1: 1}
    counts = [[(r["calls"], r["repaired_calls"], r["failed_calls"]) for r in step] for step in replies]
    assert counts == [[(1, 1, 0), (1, 0, 0)], [(0, 0, 0)] * 2, [(1, 1, 1), (1, 0, 0)], [(0, 0, 0)] * 2, [(1, 1, 0)]]
    # each stream's next call was drafted from the text of its own previous row
    assert policy.previous == [[(None, H), (None, H)], [("row 1", H), ("row 2", H)], [("row 3", H)]]
    assert streams[0].previous_text == "row 5"
    np.testing.assert_array_equal(replies[-1][0]["chunk"], np.full((H, D), 5.0))


def test_a_served_client_counts_chunks_and_calls_warns():
    policy = RowPolicy()
    with ServerThread(PolicyServer(policy)) as thread, PolicyClient(thread.url) as client:
        client.reset()
        obs = observations(1)[0]
        for _ in range(2 * H + 1):
            client.act(obs)
        client.predict_chunk(obs)
        assert (client.chunks, client.repaired_calls, client.failed_calls) == (4, 2, 1)  # rows 1 to 4
        with pytest.warns(DeprecationWarning, match=r"PolicyClient\.calls .* PolicyClient\.chunks"):
            assert client.calls == 4
