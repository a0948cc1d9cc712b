"""A served vla0 policy as a local one: ``PolicyClient`` speaks to ``vla0 serve``.

    from vla0.serve.client import PolicyClient
    policy = PolicyClient("ws://gpu-box:8000", token="...")
    policy.reset()                      # a new episode: the server clears this connection's ensembling
    action = policy.act(obs)            # [D], ensembled on the server as the checkpoint says
    chunk = policy.predict_chunk(obs)   # [H, D]
    policy.metadata                     # horizon, action_dim, cameras, image size, state use, ...

The interface is ``vla0.policy.local.Policy``'s, and so are the observations (vla0's dict or
LeRobot's flat form). It needs numpy, msgpack and websockets only (``pip install
vla0[client]``): no torch. Cameras the policy does not read are left out before sending.

The connection is one episode stream: the server keeps the episode's ensembling queue and,
under ``--decode speculative``, the previous chunk that drafts the next. If the connection
drops (the server restarted, the network blinked) before the episode's first ``act`` or
``predict_chunk`` was answered, the call reconnects and resends, for up to ``timeout`` seconds:
nothing was lost. After that, a lost connection means the server's state of the episode is
gone, and resuming on a fresh stream would make the arm jump: every ``act``/``predict_chunk``
raises ``EpisodeLost`` until ``reset()``, which connects again. A server that comes back
serving another checkpoint is refused. After ``close()`` every call is refused: a closed
client never opens a new connection behind the caller's back. No reply within ``timeout``
raises ``ServerTimeout`` and drops the connection, so a late reply can never answer the next
request. Every failure of the connection or the server is one of this module's exceptions
(``ClientError`` and its subclasses), one line each; never one of websockets' own.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from contextlib import ExitStack

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus, InvalidURI, WebSocketException
from websockets.sync.client import ClientConnection, connect
from websockets.uri import parse_uri

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.moved import REMOVED_IN
from vla0.policy.observations import as_observation
from vla0.serve.wire import SCHEMA_VERSION, WireError, pack, unpack

MAX_REPLY = 16 << 20  # bytes: a reply is an action chunk or the metadata
TRY_AGAIN_LATER = 1013  # the close code of a server at its --max-connections limit
MESSAGE_TOO_BIG = 1009
STATEFUL = ("act", "predict_chunk")  # requests that change the episode's state on the server


class ClientError(UserError):
    """A failure of the connection to a served policy or of the server (one line)."""


class ServerError(ClientError):
    """The server answered a request with an error (the message is the server's)."""


class ServerUnavailable(ClientError):
    """No connection to the server could be made (within the timeout), or it was lost."""


class ServerTimeout(ClientError, TimeoutError):
    """The server did not answer within the timeout."""


class EpisodeLost(ServerUnavailable):
    """The connection was lost mid-episode: the server's state of the episode is gone; call ``reset()``."""


class ClientClosed(ClientError):
    """A call on a client after ``close()``."""


class RequestTooLarge(ClientError):
    """A request over the server's message size limit (nothing was sent)."""


class _Retry(Exception):
    """A connection attempt that may succeed if tried again; ``full``: the server is at its connection limit."""

    def __init__(self, why: str, full: bool = False):
        super().__init__(why)
        self.full = full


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
        self.chunks = self.repaired_calls = self.failed_calls = 0  # as vla0.policy.local.Policy keeps them
        self._ws: ClientConnection | None = None
        self._open = ExitStack()  # holds the connection (connect() used as a context manager, as websockets asks)
        self._lock = threading.Lock()
        self._closed = False
        self._next_id = 0
        self._episode_live = False  # an act/predict_chunk of this episode was answered: the server holds state
        self._lost: str | None = None  # why the connection of a live episode was lost (until reset())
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

    @property
    def calls(self) -> int:
        """Deprecated: ``chunks`` (the chunks the server predicted for this client), as ``Policy.calls``."""
        warnings.warn(
            "PolicyClient.calls is deprecated: use PolicyClient.chunks (the number of chunks predicted); "
            f"the old name goes in vla0 {REMOVED_IN}",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.chunks

    def reset(self) -> None:
        """A new episode: the server clears this connection's ensembling and draft. After a lost
        connection it connects again (the only call that does, once an episode is under way)."""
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
            wanted = {camera_key(c, out[IMAGES]) for c in self.cameras}
            out[IMAGES] = {k: v for k, v in out[IMAGES].items() if k in wanted}
        return out

    def _connect(self, patience: float) -> None:
        """Connect, retrying for ``patience`` seconds; read the metadata the server sends first."""
        deadline = time.monotonic() + patience
        delay, last, full = 0.05, None, None
        while True:
            try:
                self._open_once()
                return
            except _Retry as e:
                last = str(e)
                full = last if e.full else full
            if time.monotonic() + delay > deadline:
                if full is not None:
                    raise ServerUnavailable(f"{self.url} refused the connection: {full} (tried for {patience:g} s)")
                raise ServerUnavailable(f"cannot reach a vla0 server at {self.url} within {patience:g} s: {last}")
            time.sleep(delay)
            delay = min(delay * 2, 1.0)

    def _open_once(self) -> None:
        """One connection attempt: the handshake, then the metadata. ``_Retry`` when it may be transient
        (refused, reset, a server closing while it accepts), ``ServerUnavailable`` when it is not."""
        headers = {"Authorization": f"Bearer {self.token}"} if self.token is not None else None
        try:
            ws = self._open.enter_context(
                connect(
                    self.url,
                    additional_headers=headers,
                    compression=None,
                    open_timeout=self.connect_timeout,
                    proxy=None,
                    max_size=MAX_REPLY,
                )
            )
        except InvalidStatus as e:
            code = e.response.status_code
            if code == 401:
                what = "no token was given" if self.token is None else "the token is wrong"
                raise ServerUnavailable(f"{self.url} refused the connection: {what} (HTTP 401)") from None
            raise ServerUnavailable(f"{self.url} refused the websocket handshake: HTTP {code}") from None
        except (InvalidURI, ValueError) as e:  # ValueError: a port out of range, a host IDNA cannot encode
            raise UserError(f"{self.url} is not a websocket address: {e}") from None
        except (OSError, TimeoutError, WebSocketException) as e:
            # websockets raises ConnectionClosedError here when the server closes a connection it has
            # just accepted (a server being stopped or killed): as transient as a refused connection
            raise _Retry(_why(e)) from None
        self._ws = ws
        try:
            hello = unpack(ws.recv(timeout=self.timeout))
        except ConnectionClosed as e:
            self._drop()
            if e.rcvd is not None and e.rcvd.code == TRY_AGAIN_LATER:  # at its --max-connections limit
                raise _Retry(e.rcvd.reason or "the server is at its connection limit", full=True) from None
            raise _Retry(f"the connection closed before the metadata: {_why(e)}") from None
        except (TimeoutError, OSError, WebSocketException, WireError) as e:
            self._drop()
            raise ServerUnavailable(f"{self.url} sent no vla0 metadata on connect: {_why(e)}") from None
        meta = hello.get("metadata")
        if hello.get("kind") != "metadata" or not isinstance(meta, dict):
            self._drop()
            raise ServerUnavailable(f"{self.url} is not a vla0 server: its first message is {hello.get('kind')!r}")
        if meta.get("schema") != SCHEMA_VERSION:
            self._drop()
            raise ServerUnavailable(
                f"{self.url} speaks wire schema {meta.get('schema')}; this client speaks "
                f"{SCHEMA_VERSION}: install the same vla0 version on both sides"
            )
        old = self.metadata.get("policy_digest")
        if old is not None and meta.get("policy_digest") != old:
            self._drop()
            raise ServerUnavailable(
                f"{self.url} now serves another checkpoint ({meta.get('checkpoint')}, digest "
                f"{meta.get('policy_digest')}; it served {old}): make a new PolicyClient"
            )
        self.metadata = meta

    def _drop(self, why: str | None = None) -> None:
        """Close the connection; ``why`` it was lost, which a live episode keeps until ``reset()``."""
        if why is not None and self._episode_live and self._lost is None:
            self._lost = why
        self._ws = None
        try:
            self._open.close()
        except (OSError, WebSocketException):
            pass  # closing a connection that is already broken

    def _episode_lost(self, kind: str) -> EpisodeLost:
        return EpisodeLost(
            f"{kind!r} refused: the connection to {self.url} was lost mid-episode ({self._lost}), and "
            "with it the server's state of this episode (its ensembling queue and the previous chunk "
            "that drafts the next); call reset() to start a new episode (it reconnects)"
        )

    def _check_size(self, data: bytes, kind: str) -> None:
        limit = self.metadata.get("limits", {}).get("max_message_bytes")
        if limit is not None and len(data) > limit:
            raise RequestTooLarge(
                f"this {kind!r} request is {len(data)} bytes, over the limit of {limit} bytes of "
                f"{self.url} (max_message_bytes): send smaller or fewer images (uint8 frames are "
                "8x smaller than float64)"
            )

    def _request(self, message: dict) -> dict:
        kind = message["kind"]
        with self._lock:
            if self._closed:
                raise ClientClosed(f"this PolicyClient of {self.url} was closed: make a new PolicyClient")
            if kind in STATEFUL and self._lost is not None:
                raise self._episode_lost(kind)
            self._next_id += 1
            message = {**message, "id": self._next_id}
            data = pack(message)  # a bad value fails here, before anything is sent
            self._check_size(data, kind)
            for attempt in (0, 1):
                if self._ws is None:
                    self._connect(self.timeout)
                try:
                    self._ws.send(data)
                    raw = self._ws.recv(timeout=self.timeout)
                    break
                except TimeoutError:
                    self._drop(f"no reply within {self.timeout:g} s")
                    raise ServerTimeout(
                        f"no reply from {self.url} within {self.timeout:g} s to {kind!r} "
                        "(the server is overloaded or stuck; the connection was dropped)"
                    ) from None
                except (OSError, WebSocketException) as e:
                    why = _why(e)
                    self._drop(why)
                    if kind in STATEFUL and self._lost is not None:
                        raise self._episode_lost(kind) from None
                    if attempt:  # before the episode's first answer nothing is lost: reconnect once, resend
                        raise ServerUnavailable(f"lost the connection to {self.url}: {why}") from None
            reply = self._reply(raw, message)
            if kind == "reset":
                self._episode_live, self._lost = False, None
            elif kind in STATEFUL:
                self._episode_live = True
        self.chunks += reply.get("calls", 0)  # the wire's "calls": chunks the model predicted for this request
        self.repaired_calls += reply.get("repaired_calls", 0)
        self.failed_calls += reply.get("failed_calls", 0)
        return reply

    def _reply(self, raw, message: dict) -> dict:
        """The server's answer to ``message``; an error reply is a ServerError. A reply that cannot be
        read or answers another request drops the connection: the stream is out of step."""
        try:
            reply = unpack(raw)
        except WireError as e:
            self._drop(f"an unreadable reply: {e}")
            raise ServerError(f"{self.url} sent a reply this client cannot read: {e}") from None
        if reply["kind"] == "error":
            raise ServerError(f"{self.url}: {reply.get('error')}")
        if reply.get("id") != message["id"] or reply["kind"] != message["kind"]:
            self._drop("a reply out of step")
            raise ServerError(
                f"{self.url} answered {reply['kind']!r} request {reply.get('id')} to "
                f"{message['kind']!r} request {message['id']}"
            )
        return reply


def _why(e: BaseException) -> str:
    """One line saying how a connection failed (a close frame's code and reason when there was one)."""
    if isinstance(e, ConnectionClosed) and e.rcvd is not None:
        if e.rcvd.code == MESSAGE_TOO_BIG:
            return f"the server closed it: a message over its size limit (code 1009: {e.rcvd.reason})"
        return f"the server closed it with code {e.rcvd.code}" + (f" ({e.rcvd.reason})" if e.rcvd.reason else "")
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
