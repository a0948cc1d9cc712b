"""What ``vla0 serve`` holds is bounded: connections, requests waiting for the model, messages
buffered per connection, and the size of one message. Each bound is met by real clients on a
real server (the tiny trained checkpoint): the connection past the limit is refused with a
reason and the others keep being served; requests past the pending bound wait rather than pile
up; a client that pipelines large messages is paused after one buffered message (TCP holds the
rest on the client's side); a request over the size limit is refused by the client before it is
sent, and a raw one closes its connection with code 1009."""

import threading
import time
import urllib.request

import numpy as np
import pytest
from conftest import random_sample
from test_client_episodes import gated, one_line_client_error
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vla0.cli import main
from vla0.policy.local import Policy
from vla0.serve.client import PolicyClient, RequestTooLarge, ServerUnavailable
from vla0.serve.server import PolicyServer, ServerThread
from vla0.serve.wire import pack, unpack


def observations(n, seed=0, side=64):
    rng = np.random.default_rng(seed)
    return [random_sample(rng, with_actions=False, side=side) for _ in range(n)]


def raw(url, **kwargs):
    return connect(url, compression=None, proxy=None, max_size=None, legacy=True, **kwargs)


def health(url) -> dict:
    import json

    with urllib.request.urlopen(url.replace("ws://", "http://") + "/healthz", timeout=10) as response:
        return json.loads(response.read())


def wait_for(condition, what: str, seconds: float = 30.0):
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def test_a_connection_past_max_connections_is_refused_and_the_others_are_served(checkpoint, local):
    obs = observations(3)
    srv = PolicyServer(Policy.from_pretrained(checkpoint, device="cpu"), max_connections=2)
    with ServerThread(srv) as thread:
        a, b = PolicyClient(thread.url), PolicyClient(thread.url)
        assert a.metadata["limits"]["max_connections"] == 2
        with pytest.raises(ServerUnavailable) as e:
            PolicyClient(thread.url, connect_timeout=0.3)
        reason = "vla0 serve is at its --max-connections limit (2): try again later"
        assert one_line_client_error(e.value) == f"{thread.url} refused the connection: {reason} (tried for 0.3 s)"
        ws = raw(thread.url)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)  # no metadata: the close frame
        assert (closed.value.rcvd.code, closed.value.rcvd.reason) == (1013, reason)
        for client in (a, b):  # the two admitted connections are served on, exactly
            client.reset()
            local.reset()
            assert all(np.array_equal(client.act(o), local.act(o)) for o in obs)
        assert health(thread.url)["refused_connections"] >= 2 and srv.connections == 2
        a.close()
        wait_for(lambda: srv.connections == 1, "the server to see the closed connection")
        with PolicyClient(thread.url) as c:  # a slot is free again
            assert np.array_equal(c.predict_chunk(obs[0]), local.predict_chunk(obs[0]))
        b.close()


def test_the_batch_queue_is_bounded_and_waiting_requests_are_served_in_the_end(checkpoint, local):
    slow = gated(checkpoint)
    obs = observations(5, seed=1)
    srv = PolicyServer(slow, max_batch=1, max_pending=2)
    with ServerThread(srv) as thread:
        sockets = [raw(thread.url) for _ in obs]
        for ws in sockets:
            unpack(ws.recv(timeout=10))  # the metadata
        for i, (ws, o) in enumerate(zip(sockets, obs)):
            ws.send(pack({"kind": "predict_chunk", "obs": o, "id": i}))
        # one request is in the (stuck) model, two are queued, the other two wait to be queued
        wait_for(lambda: srv.requests == 5 and srv.batcher.queue.qsize() == 2, "five requests read")
        time.sleep(0.2)
        assert srv.batcher.queue.qsize() == 2 == srv.batcher.queue.maxsize
        slow.gate.set()
        for i, (ws, o) in enumerate(zip(sockets, obs)):
            reply = unpack(ws.recv(timeout=60))
            assert reply["id"] == i and np.array_equal(reply["chunk"], local.predict_chunk(o))
            ws.close()
        assert srv.batcher.batch_sizes[1] == 5


def test_a_pipelining_client_is_paused_after_one_buffered_message(checkpoint):
    """While a request waits for the model, a client that keeps sending 4 MiB messages gets few of
    them off its hands: the server buffers one (``vla0.serve.server.MAX_QUEUE``) beyond the one being answered, then
    stops reading, and TCP's buffers hold about two more (websockets' default buffered 16)."""
    slow = gated(checkpoint)
    srv = PolicyServer(slow, max_batch=1)
    big, sent = b"\0" * (4 << 20), []
    with ServerThread(srv) as thread:
        ws = raw(thread.url)
        unpack(ws.recv(timeout=10))
        ws.send(pack({"kind": "predict_chunk", "obs": observations(1)[0], "id": 0}))  # holds the handler

        def pipeline():
            for _ in range(24):
                ws.send(big)  # blocks once the server stops reading and TCP's buffers are full
                sent.append(1)

        sender = threading.Thread(target=pipeline, daemon=True)
        sender.start()
        last, still = -1, 0.0
        while still < 2.0:  # until no message has gone for 2 s
            time.sleep(0.25)
            still = still + 0.25 if len(sent) == last else 0.0
            last = len(sent)
        print(f"{len(sent)} messages of 4 MiB left the client")
        assert len(sent) <= 8, f"{len(sent)} messages of 4 MiB left the client"
        slow.gate.set()  # the server answers the request, then the 24 messages (errors: not msgpack maps)
        assert unpack(ws.recv(timeout=60))["kind"] == "predict_chunk"
        sender.join(timeout=60)
        replies = [unpack(ws.recv(timeout=60)) for _ in range(24)]
        assert all(r["kind"] == "error" for r in replies) and len(sent) == 24
        ws.close()


def test_a_request_over_the_message_limit_is_refused_by_the_client_in_one_line(checkpoint, local):
    small, large = observations(1, side=32)[0], observations(1, side=128)[0]  # 6 KB, 98 KB of pixels
    srv = PolicyServer(Policy.from_pretrained(checkpoint, device="cpu"), max_message_bytes=50_000)
    with ServerThread(srv) as thread:
        client = PolicyClient(thread.url)
        assert client.metadata["limits"]["max_message_bytes"] == 50_000
        with pytest.raises(RequestTooLarge) as e:
            client.act(large)
        line = one_line_client_error(e.value)
        assert line.startswith("this 'act' request is 98") and f"over the limit of 50000 bytes of {thread.url}" in line
        client.reset()
        local.reset()
        assert np.array_equal(client.act(small), local.act(small))  # nothing was sent: the connection is good
        # a server that reads less than it says (or a client that does not check) closes with 1009:
        client.metadata = {**client.metadata, "limits": {}}
        with pytest.raises(ServerUnavailable) as e:
            client.act(large)
        assert "the server closed it: a message over its size limit (code 1009" in one_line_client_error(e.value)
        client.close()


LIMIT_FLAGS = [
    (["--max-connections", "0"], "--max-connections must be >= 1, got 0"),
    (["--max-pending", "0"], "--max-pending must be >= 1, got 0"),
    (["--max-message-mb", "0"], "--max-message-mb must be a positive number of MiB, got 0"),
    (["--max-message-mb", "nan"], "--max-message-mb must be a positive number of MiB, got nan"),
]  # fmt: skip


@pytest.mark.parametrize("flags, message", LIMIT_FLAGS, ids=[" ".join(f) for f, _ in LIMIT_FLAGS])
def test_serve_refuses_bad_limits_in_one_line(checkpoint, capsys, flags, message):
    assert main(["serve", "--policy", str(checkpoint), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"vla0 serve: error: {message}"
