"""``vla0 serve --decode speculative``: every connection drafts from its own previous chunk.

Two connections play two different episode streams at once through one server. Served
speculative must give exactly served greedy's and local greedy's actions, and the server's
decode counters must be the sum of what each stream costs alone under local speculative
decoding: a draft taken from the other connection's chunk would accept other tokens. Over a
websocket two lockstep clients rarely land in one model call (each reply comes back alone),
so a second test puts the two streams' requests into the batcher together: every call is a
batch of two rows, each verified against its own stream's draft."""

import asyncio
import threading

import numpy as np
import pytest
from conftest import TRAJECTORY

from vla0.cli import main
from vla0.policy.local import Policy
from vla0.recipe.ensemble import EnsembleConfig
from vla0.serve.client import PolicyClient
from vla0.serve.server import PolicyServer, ServerThread

H, D, BINS, EPISODE = TRAJECTORY  # of the trained fixture (conftest)
ENSEMBLE = EnsembleConfig(mode="v1", execute_steps=1)


@pytest.fixture(scope="module")
def streams(trained):
    """Two episode streams at different points of the trajectory, each played alone locally:
    (streams, greedy actions per stream, a speculative Policy that played both one after the other)."""
    model, episode = trained
    streams = [episode, episode[3:] + episode[:3]]
    local, alone = [], Policy(model, ENSEMBLE, decode="speculative")
    for stream in streams:
        greedy = Policy(model, ENSEMBLE, decode="greedy")
        local.append([greedy.act(o) for o in stream])
        alone.reset()
        for o in stream:
            alone.act(o)
    return streams, local, alone


def same_actions(got, want) -> bool:
    return all(len(g) == len(w) and all(np.array_equal(a, b) for a, b in zip(g, w)) for g, w in zip(got, want))


def serve_streams(policy: Policy, streams: list[list[dict]]) -> tuple[list[list[np.ndarray]], PolicyServer]:
    server = PolicyServer(policy, max_batch=4)
    got, errors, barrier = [None] * len(streams), [], threading.Barrier(len(streams))
    with ServerThread(server) as thread:
        clients = [PolicyClient(thread.url) for _ in streams]
        assert clients[0].metadata["decode"] == policy.decode and clients[0].metadata["constraint"] == "tokens"

        def run(i):
            try:
                clients[i].reset()
                barrier.wait()
                got[i] = [clients[i].act(o) for o in streams[i]]
            except Exception as e:  # reported below
                errors.append(e)

        threads = [threading.Thread(target=run, args=(i,)) for i in range(len(streams))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        for c in clients:
            c.close()
    assert not errors
    return got, server


def test_served_speculative_is_greedy_per_connection_with_its_own_drafts(trained, streams):
    model, _ = trained
    streams, local, alone = streams
    served = {decode: serve_streams(Policy(model, ENSEMBLE, decode=decode), streams)
              for decode in ("greedy", "speculative")}  # fmt: skip
    for decode, (got, _) in served.items():
        assert same_actions(got, local), decode
    spec, greedy = served["speculative"][1].policy, served["greedy"][1].policy
    assert greedy.forward_passes == greedy.generated_tokens and greedy.accepted_draft_tokens == 0
    assert spec.generated_tokens == greedy.generated_tokens == alone.generated_tokens
    assert spec.accepted_draft_tokens > 0 and spec.forward_passes < spec.generated_tokens
    # each connection drafted from its own previous chunk: exactly what each stream costs alone
    assert (spec.forward_passes, spec.accepted_draft_tokens) == (alone.forward_passes, alone.accepted_draft_tokens)


def test_the_rows_of_one_batch_each_draft_from_their_own_stream(trained, streams):
    from vla0.policy.stream import EpisodeStream

    model, _ = trained
    streams, local, alone = streams
    server = PolicyServer(Policy(model, ENSEMBLE, decode="speculative"), max_batch=4)
    episodes = [EpisodeStream(ENSEMBLE) for _ in streams]
    got = [[] for _ in streams]

    async def play():
        worker = asyncio.create_task(server.batcher.run())
        await asyncio.sleep(0)  # the batcher makes its queue
        for step in range(len(streams[0])):  # both streams' requests are queued before the batcher wakes
            replies = await asyncio.gather(*(server._dispatch(e, "act", {"obs": s[step]})
                                             for e, s in zip(episodes, streams)))  # fmt: skip
            for g, r in zip(got, replies):
                g.append(r["action"])
        worker.cancel()

    asyncio.run(play())
    assert dict(server.batcher.batch_sizes) == {2: len(streams[0])}  # every model call: both streams
    assert same_actions(got, local)
    spec = server.policy
    assert (spec.forward_passes, spec.accepted_draft_tokens) == (alone.forward_passes, alone.accepted_draft_tokens)
    assert spec.accepted_draft_tokens > 0


def test_serve_has_the_decode_flags(capsys):
    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    out = capsys.readouterr().out
    assert "--decode {greedy,speculative}" in out and "--constraint {tokens,grammar}" in out
    with pytest.raises(SystemExit) as e:
        main(["serve", "--policy", "x", "--decode", "beam"])
    assert e.value.code == 2 and "--decode: invalid choice: 'beam'" in capsys.readouterr().err
