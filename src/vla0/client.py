"""A served vla0 policy as a local one: ``PolicyClient`` speaks to ``vla0 serve``.

    from vla0.client import PolicyClient
    policy = PolicyClient("ws://gpu-box:8000", token="...")
    policy.reset()                      # a new episode: the server clears this connection's ensembling
    action = policy.act(obs)            # [D], ensembled on the server as the checkpoint says
    chunk = policy.predict_chunk(obs)   # [H, D]
    policy.metadata                     # horizon, action_dim, cameras, image size, state use, ...

The interface is ``vla0.policy.Policy``'s, and so are the observations (vla0's dict or
LeRobot's flat form). It needs numpy, msgpack and websockets only (``pip install
vla0[client]``): no torch. Cameras the policy does not read are left out before sending.

The connection is one episode stream. If it drops (the server restarted, the network
blinked), the next call reconnects and resends, for up to ``timeout`` seconds; the new
connection starts with empty ensembling, as after ``reset()``. A server that comes back
serving another checkpoint is refused. After ``close()`` every call is refused: a closed
client never opens a new connection behind the caller's back. No reply within ``timeout`` raises
``ServerTimeout`` and drops the connection, so a late reply can never answer the next request.
"""

from __future__ import annotations

import math
import threading
import time
from contextlib import ExitStack

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
from websockets.sync.client import ClientConnection, connect
from websockets.uri import parse_uri

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE
from vla0.observations import as_observation
from vla0.wire import SCHEMA_VERSION, WireError, pack, unpack

MAX_REPLY = 16 << 20  # bytes: a reply is an action chunk or the metadata


class ServerError(UserError):
    """The server answered a request with an error (the message is the server's)."""


class ServerUnavailable(UserError):
    """No connection to the server could be made (within the timeout)."""


class ServerTimeout(UserError, TimeoutError):
    """The server did not answer within the timeout."""


def check_address(url: str) -> None:
    """A ws:// or wss:// URL websockets can connect to (host, port in range), or a UserError."""
    try:
        parse_uri(url)
    except (InvalidURI, ValueError) as e:
        hint = " (an IPv6 address goes in brackets: ws://[::1]:8000)" if url.count(":") > 2 and "[" not in url else ""
        raise UserError(f"{url} is not a websocket address: {e}{hint}") from None


def check_token(token, what: str) -> None:
    """A token an HTTP header can carry: a non-empty string on one line."""
    if not isinstance(token, str):
        raise UserError(f"{what} must be a string, got {type(token).__name__}")
    if not token.strip():
        raise UserError(f"{what} is empty")
    if any(ord(c) < 32 or ord(c) == 127 for c in token):
        raise UserError(f"{what} holds a line break or another control character: a token is one line of text")


def _seconds(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise UserError(f"{name} must be a positive number of seconds, got {value!r}")
    return float(value)


class PolicyClient:
    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0, connect_timeout: float = 10.0):
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise UserError(f"a served policy's address starts with ws:// or wss://, got {url!r}")
        check_address(url)
        timeout, connect_timeout = _seconds("timeout", timeout), _seconds("connect_timeout", connect_timeout)
        if token is not None:
            check_token(token, "the token")
        self.url, self.token, self.timeout, self.connect_timeout = url, token, timeout, connect_timeout
        self.calls = self.repaired_calls = self.failed_calls = 0  # as vla0.policy.Policy keeps them
        self._ws: ClientConnection | None = None
        self._open = ExitStack()  # holds the connection (connect() used as a context manager, as websockets asks)
        self._lock = threading.Lock()
        self._closed = False
        self._next_id = 0
        self.metadata: dict = {}
        with self._lock:
            self._connect(connect_timeout)

    # -- the policy interface
    @property
    def horizon(self) -> int:
        return self.metadata["horizon"]

    @property
    def action_dim(self) -> int:
        return self.metadata["action_dim"]

    @property
    def cameras(self) -> list[str]:
        return list(self.metadata["cameras"])

    def reset(self) -> None:
        self._request({"kind": "reset"})

    def act(self, obs: dict) -> np.ndarray:  # [D]
        return self._request({"kind": "act", "obs": self._outgoing(obs)})["action"]

    def predict_chunk(self, obs: dict, steps: int | None = None) -> np.ndarray:  # [H, D], or [steps, D]
        message = {"kind": "predict_chunk", "obs": self._outgoing(obs)}
        if steps is not None:
            message["steps"] = steps  # only the first steps timesteps are generated
        return self._request(message)["chunk"]

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._drop()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the connection
    def _outgoing(self, obs) -> dict:
        """The observation in vla0's form, holding only what the policy reads (its cameras, the
        instruction, the state): simulator extras are not sent."""
        obs = as_observation(obs)
        out = {k: obs[k] for k in (IMAGES, INSTRUCTION, STATE) if k in obs}
        if isinstance(out.get(IMAGES), dict):
            wanted = set(self.cameras) | {c.rsplit(".", 1)[-1] for c in self.cameras}
            out[IMAGES] = {k: v for k, v in out[IMAGES].items() if k in wanted}
        return out

    def _connect(self, patience: float) -> None:
        """Connect, retrying for ``patience`` seconds; read the metadata the server sends first."""
        headers = {"Authorization": f"Bearer {self.token}"} if self.token is not None else None
        deadline = time.monotonic() + patience
        delay, last = 0.05, None
        while True:
            try:
                ws = self._open.enter_context(connect(self.url, additional_headers=headers, compression=None,
                                                      open_timeout=self.connect_timeout, proxy=None, max_size=MAX_REPLY))  # fmt: skip
                break
            except InvalidStatus as e:
                code = e.response.status_code
                if code == 401:
                    what = "no token was given" if self.token is None else "the token is wrong"
                    raise ServerUnavailable(f"{self.url} refused the connection: {what} (HTTP 401)") from None
                raise ServerUnavailable(f"{self.url} refused the websocket handshake: HTTP {code}") from None
            except (InvalidURI, ValueError) as e:  # ValueError: a port out of range, a host IDNA cannot encode
                raise UserError(f"{self.url} is not a websocket address: {e}") from None
            except (OSError, InvalidHandshake, TimeoutError) as e:
                last = e
            if time.monotonic() + delay > deadline:
                raise ServerUnavailable(f"cannot reach a vla0 server at {self.url} within {patience:g} s: "
                                        f"{type(last).__name__}: {last}") from None  # fmt: skip
            time.sleep(delay)
            delay = min(delay * 2, 1.0)
        self._ws = ws
        try:
            hello = unpack(ws.recv(timeout=self.timeout))
        except (TimeoutError, ConnectionClosed, WireError) as e:
            self._drop()
            raise ServerUnavailable(f"{self.url} sent no vla0 metadata on connect: {type(e).__name__}: {e}") from None
        meta = hello.get("metadata")
        if hello.get("kind") != "metadata" or not isinstance(meta, dict):
            self._drop()
            raise ServerUnavailable(f"{self.url} is not a vla0 server: its first message is {hello.get('kind')!r}")
        if meta.get("schema") != SCHEMA_VERSION:
            self._drop()
            raise ServerUnavailable(f"{self.url} speaks wire schema {meta.get('schema')}; this client speaks "
                                    f"{SCHEMA_VERSION}: install the same vla0 version on both sides")  # fmt: skip
        old = self.metadata.get("policy_digest")
        if old is not None and meta.get("policy_digest") != old:
            self._drop()
            raise ServerUnavailable(f"{self.url} now serves another checkpoint ({meta.get('checkpoint')}, digest "
                                    f"{meta.get('policy_digest')}; it served {old}): make a new PolicyClient")  # fmt: skip
        self.metadata = meta

    def _drop(self) -> None:
        self._ws = None
        self._open.close()

    def _request(self, message: dict) -> dict:
        with self._lock:
            if self._closed:
                raise UserError(f"this PolicyClient of {self.url} was closed: make a new PolicyClient")
            self._next_id += 1
            message = {**message, "id": self._next_id}
            data = pack(message)  # a bad value fails here, before anything is sent
            for attempt in (0, 1):
                if self._ws is None:
                    self._connect(self.timeout)
                try:
                    self._ws.send(data)
                    raw = self._ws.recv(timeout=self.timeout)
                    break
                except TimeoutError:
                    self._drop()
                    raise ServerTimeout(
                        f"no reply from {self.url} within {self.timeout:g} s to {message['kind']!r} "
                        "(the server is overloaded or stuck; the connection was dropped)"
                    ) from None
                except (ConnectionClosed, OSError) as e:
                    self._drop()  # the server restarted or the network dropped: reconnect once, resend
                    if attempt:
                        raise ServerUnavailable(f"lost the connection to {self.url}: {type(e).__name__}: {e}") from None
            reply = unpack(raw)
        if reply["kind"] == "error":
            raise ServerError(f"{self.url}: {reply.get('error')}")
        if reply.get("id") != message["id"]:
            raise ServerError(f"{self.url} answered request {reply.get('id')} to request {message['id']}")
        self.calls += reply.get("calls", 0)
        self.repaired_calls += reply.get("repaired_calls", 0)
        self.failed_calls += reply.get("failed_calls", 0)
        return reply
