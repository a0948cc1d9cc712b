"""``PolicyClient`` when the connection goes: an episode is never resumed on a fresh stream, and
every failure is one of ``vla0.serve.client``'s exceptions, never one of websockets' own.

A real server (the tiny trained checkpoint) on an ephemeral port is stopped mid-episode and
started again on the same port: the client must refuse to go on (the server's ensembling
queue and speculative draft are gone) until ``reset()``, which connects again; before the
first answer of an episode a reconnect is fine. A server being stopped or killed still
completes TCP handshakes for a moment and then closes what it accepted: a listener that does
exactly that makes websockets raise ``ConnectionClosedError`` from its handshake, which the
client must report as ``ServerUnavailable``. A ``vla0 serve`` process killed 50 ms into a
request is the same failure end to end (slow: it loads the model in a subprocess)."""

import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import random_sample
from websockets.exceptions import WebSocketException

from vla0.policy.local import Policy
from vla0.serve.client import ClientError, EpisodeLost, PolicyClient, ServerTimeout, ServerUnavailable
from vla0.serve.server import PolicyServer, ServerThread


@pytest.fixture(scope="module")
def policy(checkpoint):
    return Policy.from_pretrained(checkpoint, device="cpu")  # shared by the servers of a test


def observations(n, seed=0):
    rng = np.random.default_rng(seed)
    return [random_sample(rng, with_actions=False) for _ in range(n)]


class GatedPolicy(Policy):
    """The real policy; every model call waits for ``gate`` (a GPU that is stuck, or still busy)."""

    gate: threading.Event

    def predict_chunks(self, observations, *args, **kwargs):
        assert self.gate.wait(timeout=60)
        return super().predict_chunks(observations, *args, **kwargs)


def gated(checkpoint) -> GatedPolicy:
    policy = GatedPolicy.from_pretrained(checkpoint, device="cpu")
    policy.gate = threading.Event()
    return policy


class DyingListener:
    """A port that completes TCP handshakes and closes each connection at once: a server process
    being stopped or killed (its listening socket lingers a moment after its connections go)."""

    def __init__(self, port: int = 0):
        self.sock = socket.create_server(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.accepted = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:  # closed: the test is over
                return
            self.accepted += 1
            conn.close()

    def close(self):
        self.sock.close()
        self.thread.join(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def one_line_client_error(error: BaseException) -> str:
    """The failure as the caller sees it: one of vla0.serve.client's exceptions, one line, nothing of websockets."""
    assert isinstance(error, ClientError) and not isinstance(error, WebSocketException), repr(error)
    assert error.__cause__ is None and (error.__suppress_context__ or error.__context__ is None), "a chained error"
    assert "\n" not in str(error)
    return str(error)


# -- item 18: a lost connection mid-episode is refused until reset() ----------------------
def test_a_connection_lost_mid_episode_refuses_act_and_predict_chunk_until_reset(policy, local):
    obs = observations(5)
    first = ServerThread(PolicyServer(policy, extra={"policy_digest": "aaa"})).start()
    client = PolicyClient(first.url, timeout=30)
    client.reset()
    local.reset()
    assert all(np.array_equal(client.act(o), local.act(o)) for o in obs[:2])  # the server ensembles
    first.stop()
    with ServerThread(PolicyServer(policy, extra={"policy_digest": "aaa"}), port=first.port) as second:
        for call in (lambda: client.act(obs[2]), lambda: client.predict_chunk(obs[2]), lambda: client.act(obs[3])):
            with pytest.raises(EpisodeLost) as e:
                call()
            line = one_line_client_error(e.value)
            assert re.search(r"'(act|predict_chunk)' refused: the connection to ws://\S+ was lost mid-episode", line)
            assert "ensembling queue" in line and "previous chunk" in line and "call reset()" in line
        assert second.server.connections == 0 and client._ws is None  # nothing reconnected behind the caller
        assert isinstance(e.value, ServerUnavailable)  # what callers caught before still catches it
        client.reset()  # connects again: a new episode
        local.reset()
        assert second.server.connections == 1
        assert all(np.array_equal(client.act(o), local.act(o)) for o in obs[2:])
    client.close()


def test_before_the_first_answer_of_an_episode_a_reconnect_is_silent(policy, local):
    obs = observations(3, seed=1)
    first = ServerThread(PolicyServer(policy)).start()
    client = PolicyClient(first.url, timeout=30)
    client.reset()
    first.stop()  # after reset(), before any act: the server holds nothing of this episode
    with ServerThread(PolicyServer(policy), port=first.port):
        local.reset()
        assert all(np.array_equal(client.act(o), local.act(o)) for o in obs)
    first = ServerThread(PolicyServer(policy), port=first.port).start()
    client.reset()  # the connection is gone: reset() reconnects
    client.close()
    first.stop()


def test_a_timeout_mid_episode_loses_the_episode(checkpoint, local):
    slow = gated(checkpoint)
    obs = observations(3, seed=2)
    with ServerThread(PolicyServer(slow)) as thread:
        client = PolicyClient(thread.url, timeout=30)
        slow.gate.set()
        client.reset()
        local.reset()
        assert np.array_equal(client.act(obs[0]), local.act(obs[0]))
        slow.gate.clear()  # the next model call is stuck
        client.timeout = 0.3
        first_act_needs_a_chunk = client.metadata["ensemble"]["execute_steps"] == 1
        assert first_act_needs_a_chunk  # the checkpoint ensembles every step: each act calls the model
        with pytest.raises(ServerTimeout, match=r"no reply from ws://\S+ within 0.3 s to 'act'"):
            client.act(obs[1])
        slow.gate.set()
        client.timeout = 30
        with pytest.raises(EpisodeLost, match=r"lost mid-episode \(no reply within 0.3 s\)"):
            client.act(obs[1])
        client.reset()
        local.reset()
        assert np.array_equal(client.act(obs[2]), local.act(obs[2]))
        client.close()


# -- item 23: every failure is a vla0.serve.client exception --------------------------------------
def test_a_server_that_closes_what_it_accepts_is_server_unavailable_never_a_websockets_error():
    """websockets' handshake raises ConnectionClosedError when the server closes first (about a third
    of the attempts here): twenty clients, two or three attempts each, must all get ServerUnavailable."""
    with DyingListener() as dying:
        for _ in range(20):
            with pytest.raises(ServerUnavailable) as e:
                PolicyClient(f"ws://127.0.0.1:{dying.port}", connect_timeout=0.2)
            line = one_line_client_error(e.value)
            assert line.startswith(f"cannot reach a vla0 server at ws://127.0.0.1:{dying.port} within 0.2 s: "), line
        assert dying.accepted >= 40


def test_a_server_stopped_mid_request_is_one_client_error(checkpoint, local):
    """The server goes 50 ms into a request and, in its place, the port accepts and closes (a server
    process on its way down): the first act of an episode retries, then fails as ServerUnavailable;
    mid-episode the act fails at once as EpisodeLost."""
    obs = observations(2, seed=3)
    for mid_episode in (False, True):
        slow = gated(checkpoint)
        thread = ServerThread(PolicyServer(slow)).start()
        client = PolicyClient(thread.url, timeout=3.0)
        client.reset()
        if mid_episode:
            slow.gate.set()
            local.reset()
            assert np.array_equal(client.act(obs[0]), local.act(obs[0]))
            slow.gate.clear()
        outcome = []

        def act(client=client, outcome=outcome):
            try:
                client.act(obs[1])
            except Exception as e:  # checked below
                outcome.append(e)

        caller = threading.Thread(target=act)
        caller.start()
        time.sleep(0.05)
        stopper = threading.Thread(target=thread.stop)  # closes the connections (code 1001), then waits for
        stopper.start()  # the handler, which waits for the model: let it finish once the socket is closed
        time.sleep(0.1)
        slow.gate.set()
        stopper.join(timeout=30)
        with DyingListener(thread.port):
            caller.join(timeout=30)
        slow.gate.set()
        line = one_line_client_error(outcome[0])
        if mid_episode:
            assert isinstance(outcome[0], EpisodeLost), line
            assert "lost mid-episode (the server closed it with code 1001" in line
        else:
            assert isinstance(outcome[0], ServerUnavailable) and not isinstance(outcome[0], EpisodeLost)
            assert line.startswith(f"cannot reach a vla0 server at {thread.url} within 3 s: ")
        client.close()


@pytest.mark.slow  # a `vla0 serve` process (~10 s to load)
def test_a_serve_process_killed_mid_request_is_one_client_error(checkpoint, local):
    cmd = [sys.executable, "-m", "vla0.cli", "serve", "--policy", str(checkpoint), "--port", "0"]
    obs = observations(2, seed=4)
    for mid_episode in (False, True):
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        try:
            for line in proc.stderr:
                found = re.search(r"serving .* on (ws://127\.0\.0\.1:\d+)", line)
                if found:
                    break
            else:
                pytest.fail(f"vla0 serve exited with {proc.wait()}")
            client = PolicyClient(found.group(1), timeout=1.0)
            client.reset()
            answered = 0
            if mid_episode:
                local.reset()
                assert np.array_equal(client.act(obs[0]), local.act(obs[0]))
                answered += 1
            threading.Timer(0.05, proc.send_signal, (signal.SIGKILL,)).start()
            with pytest.raises(ServerUnavailable) as e:  # EpisodeLost is one
                for _ in range(100):  # an act may be answered before the kill: the next one meets it
                    client.act(obs[1])
                    answered += 1
            one_line_client_error(e.value)
            assert isinstance(e.value, EpisodeLost) == (answered > 0), str(e.value)
            client.close()
        finally:
            proc.kill()
            proc.wait()
