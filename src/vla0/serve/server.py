"""``vla0 serve``: one checkpoint behind a websocket, for robots and simulator workers.

    server = PolicyServer(policy, token="s3cret", max_batch=8, extra={"policy_digest": ...})
    asyncio.run(server.serve("127.0.0.1", 8000))
    with ServerThread(server) as s: ...   # the same in a background thread (tests, benchmarks)

Each connection is one episode stream with its own ensembling state and its own previous
chunk (a ``ChunkPolicy`` per connection), which drafts its next chunk under ``--decode
speculative``: every row of a batched call is verified against its own stream's draft, so
the actions stay greedy's. The model is shared. The model runs in one worker thread fed by a queue:
while it runs, the asyncio loop keeps accepting messages, and every request waiting when
the model becomes free goes into the next call (``Policy.predict_chunks``, up to
``max_batch``), so N robots share one GPU. A request that fails inside a batch is retried
alone, so one bad observation never fails its neighbours.

What a request may hold is bounded by the checkpoint: its cameras (no others), 3-channel
images up to ``MAX_IMAGE_SIDE`` pixels a side, a state of the trained size, an instruction
string. Anything else is answered ``{"kind": "error", "error": "..."}`` naming the problem;
the connection stays open (a message over the size limit closes it, code 1009). What the
server holds is bounded too: at most ``max_connections`` connections (one more is closed
with code 1013 and a reason saying so), at most ``max_pending`` requests waiting for the
model (a connection past it waits before its request is queued, and reads nothing more
meanwhile), and per connection one buffered message besides the one being answered
(``MAX_QUEUE``), each at most ``max_message_bytes``. The server knows no simulator and no
robot. Wire format: ``vla0.serve.wire`` and ``docs/serving.md``.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from vla0.errors import UserError
from vla0.keys import IMAGES, INSTRUCTION, STATE, camera_key
from vla0.policy.observations import as_observation
from vla0.policy.stream import ChunkResult, EpisodeStream, as_result  # an EpisodeStream per connection
from vla0.serve.client import check_token
from vla0.serve.wire import Limits, WireError, pack, unpack

log = logging.getLogger("vla0.serve")

MAX_IMAGE_SIDE = 1024  # pixels: a camera frame larger than this is refused (the policy resizes to ~224)
MAX_STATE = 1024  # values in obs["state"]
MAX_INSTRUCTION = 4096  # characters
HEALTH_PATH = "/healthz"
KINDS = ("reset", "act", "predict_chunk", "metadata")
MAX_CONNECTIONS = 64  # --max-connections by default
MAX_QUEUE = 1  # messages a connection buffers beyond the one being answered: a client sends one request at a time


def listen_host(host: str) -> str:
    """The address to bind: an IPv6 literal may be written as in a URL, in brackets ([::1])."""
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def host_port(host: str, port: int) -> str:
    """host:port, an IPv6 literal in brackets ([::1]:8000)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def ws_url(host: str, port: int) -> str:
    """The address a client connects to (ws://[::1]:8000 for IPv6)."""
    return f"ws://{host_port(host, port)}"


def check_bind(host: str, token: str | None) -> None:
    """Only loopback may be served without a token."""
    if token is None and not is_loopback(host):
        raise UserError(f"refusing to listen on {host} without a token: anyone who can reach it could drive the "
                        "robot; give --token or --token-file (or bind 127.0.0.1)")  # fmt: skip


def _image_problem(name: str, img) -> str | None:
    if not isinstance(img, np.ndarray):
        return f"camera {name!r}: an image must be an array, got {type(img).__name__}"
    if img.dtype not in (np.uint8, np.float32, np.float64):
        return f"camera {name!r}: images must be uint8 (0-255) or float (0-1), got {img.dtype}"
    if img.ndim != 3 or 3 not in (img.shape[0], img.shape[-1]):
        return f"camera {name!r}: an image must be HxWx3 or 3xHxW, got shape {list(img.shape)}"
    sides = img.shape[:2] if img.shape[-1] == 3 else img.shape[1:]
    if min(sides) < 1 or max(sides) > MAX_IMAGE_SIDE:
        return f"camera {name!r}: image sides must be 1..{MAX_IMAGE_SIDE} pixels, got shape {list(img.shape)}"
    if img.dtype != np.uint8 and not np.isfinite(img).all():
        return f"camera {name!r}: the float image holds NaN or infinite values"
    return None


def check_observation(obs, metadata: dict) -> dict:
    """A request's observation (either form) -> vla0's dict holding exactly what the policy reads."""
    if obs is None:
        raise UserError("the request has no 'obs'")
    obs = as_observation(obs)
    instruction = obs.get(INSTRUCTION)
    if not isinstance(instruction, str):
        raise UserError(f"the observation needs an {INSTRUCTION!r} string (LeRobot form: 'task')")
    if len(instruction) > MAX_INSTRUCTION:
        raise UserError(f"the instruction has {len(instruction)} characters, over the limit of {MAX_INSTRUCTION}")
    images = obs.get(IMAGES)
    if not isinstance(images, dict):
        raise UserError(f"the observation needs {IMAGES!r}: a map of camera name -> image")
    cameras, picked, keys = metadata["cameras"], {}, {}
    for name in cameras:
        key = camera_key(name, images)
        if key is None:
            raise UserError(f"camera {name!r} is missing; this policy reads {cameras}, the observation has "
                            f"{sorted(images)}")  # fmt: skip
        problem = _image_problem(name, images[key])
        if problem:
            raise UserError(problem)
        picked[name], keys[name] = images[key], key
    extra = sorted(set(images) - set(keys.values()))
    if extra:
        raise UserError(f"camera(s) {extra} are not read by this policy (it reads {cameras}): leave them out")
    out = {IMAGES: picked, INSTRUCTION: instruction}
    state = obs.get(STATE)
    if state is not None:
        if state.size > MAX_STATE:
            raise UserError(f"obs['state'] has {state.size} values, over the limit of {MAX_STATE}")
        out[STATE] = state
    want = metadata.get("state_dim") if metadata.get("use_state") else None
    if want is not None and (state is None or state.size != want):
        got = "none" if state is None else f"{state.size} values"
        raise UserError(f"this policy was trained with a {want}-D state in its prompt: obs['state'] has {got}")
    return out


class Batcher:
    """Requests -> model calls: one worker thread, every request waiting when it is free in one call."""

    def __init__(self, policy, max_batch: int, max_pending: int):
        self.policy, self.max_batch, self.max_pending = policy, max_batch, max_pending
        self.queue: asyncio.Queue | None = None
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="vla0-model")
        self.batch_sizes: Counter[int] = Counter()  # model calls by their batch size

    async def predict(self, obs: dict, steps: int | None = None,
                      previous: tuple[str | None, int] = (None, 1)) -> ChunkResult:  # fmt: skip
        """One observation and its stream's previous chunk (text, timesteps since) -> its row of the
        batched ``predict_chunks`` call: the chunk ``[H, D]`` or ``[steps, D]``, its text, its repairs."""
        future = asyncio.get_running_loop().create_future()
        await self.queue.put((obs, steps, previous, future))  # waits while max_pending requests are queued
        return await future

    async def run(self) -> None:
        self.queue = asyncio.Queue(maxsize=self.max_pending)
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            while len(batch) < self.max_batch and not self.queue.empty():
                batch.append(self.queue.get_nowait())
            groups: dict[int | None, list] = {}  # one call per number of timesteps asked for
            for obs, steps, previous, future in batch:
                if not future.done():  # a cancelled request: its client left
                    groups.setdefault(steps, []).append((obs, previous, future))
            for steps, group in groups.items():
                outcomes = await loop.run_in_executor(self.executor, self._predict, [o for o, _, _ in group],
                                                      steps, [p for _, p, _ in group])  # fmt: skip
                for (_, _, future), outcome in zip(group, outcomes):
                    if future.done():
                        continue
                    if isinstance(outcome, BaseException):
                        future.set_exception(outcome)
                    else:
                        future.set_result(outcome)

    def _predict(self, observations: list[dict], steps: int | None, previous: list) -> list:
        """In the worker thread: one call for the batch; if it fails, each alone (so errors stay per request)."""
        try:
            return self._call(observations, steps, previous)
        except Exception as e:
            if len(observations) == 1:
                return [e]
        outcomes = []
        for obs, prev in zip(observations, previous):
            try:
                outcomes.extend(self._call([obs], steps, [prev]))
            except Exception as e:
                outcomes.append(e)
        return outcomes

    def _call(self, observations: list[dict], steps: int | None, previous: list) -> list[ChunkResult]:
        """``previous`` (each row's own previous chunk) drafts speculative decoding; greedy ignores it."""
        rows = self.policy.predict_chunks(observations, previous=previous,
                                          **({} if steps is None else {"steps": steps}))  # fmt: skip
        self.batch_sizes[len(observations)] += 1
        results = [as_result(row) for row in rows]
        if len(results) != len(observations):
            raise RuntimeError(f"predict_chunks returned {len(results)} rows for {len(observations)} observations")
        return results


class PolicyServer:
    """A policy (anything with ``predict_chunks`` and ``metadata``) behind a websocket."""

    def __init__(self, policy, *, token: str | None = None, max_batch: int = 8, extra: dict | None = None,
                 max_connections: int | None = None, max_pending: int | None = None,
                 max_message_bytes: int | None = None):  # fmt: skip
        """The limits, when None: ``MAX_CONNECTIONS``; two batches (``2 * max_batch``) pending; every
        camera at ``MAX_IMAGE_SIDE`` as float64 plus 1 MiB a message."""
        max_connections = MAX_CONNECTIONS if max_connections is None else max_connections
        max_pending = 2 * max_batch if max_pending is None else max_pending
        for flag, value in (("--max-batch", max_batch), ("--max-connections", max_connections),
                            ("--max-pending", max_pending)):  # fmt: skip
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UserError(f"{flag} must be >= 1, got {value!r}")
        if token is not None:
            check_token(token, "the token")  # one no client could send would lock every client out
        self.policy, self.token, self.max_connections = policy, token, max_connections
        self.batcher = Batcher(policy, max_batch, max_pending)
        self.ensemble = policy.ensembler.config
        # without ensembling, an act needs only the timesteps it executes (the local Policy.act's rule)
        self.act_steps = policy.act_steps() if hasattr(policy, "act_steps") else None
        cameras = len(policy.metadata["cameras"])
        self.limits = Limits(max_array_elements=MAX_IMAGE_SIDE * MAX_IMAGE_SIDE * 3)
        if max_message_bytes is None:
            max_message_bytes = cameras * self.limits.max_array_elements * 8 + (1 << 20)  # float64 frames + slack
        elif isinstance(max_message_bytes, bool) or not isinstance(max_message_bytes, int) or max_message_bytes < 1:
            raise UserError(f"the message size limit must be a positive number of bytes, got {max_message_bytes!r}")
        self.max_message = max_message_bytes
        self.metadata = {**policy.metadata, **(extra or {}), "max_batch": max_batch,
                         "limits": {"max_image_side": MAX_IMAGE_SIDE, "max_state": MAX_STATE,
                                    "max_instruction": MAX_INSTRUCTION, "max_message_bytes": self.max_message,
                                    "max_connections": max_connections, "max_pending": max_pending}}  # fmt: skip
        self.connections = 0
        self.refused = 0  # connections closed at the --max-connections limit
        self.requests = 0
        self.errors = 0
        self.started = time.time()

    # -- HTTP: health check and token, before the websocket handshake
    def process_request(self, connection: ServerConnection, request):
        if request.path.split("?", 1)[0] == HEALTH_PATH:
            response = connection.respond(HTTPStatus.OK, json.dumps(self.health()) + "\n")
            del response.headers["Content-Type"]
            response.headers["Content-Type"] = "application/json"
            return response
        if self.token is not None:
            got = request.headers.get("Authorization")
            if got is None or not hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
                log.warning("refused a connection from %s: %s token", _peer(connection),
                            "missing" if got is None else "wrong")  # fmt: skip
                return connection.respond(HTTPStatus.UNAUTHORIZED, "vla0 serve: missing or wrong token\n")
        return None

    def health(self) -> dict:
        return {"status": "ok", "connections": self.connections, "refused_connections": self.refused,
                "requests": self.requests, "errors": self.errors,
                "batches": {str(k): v for k, v in sorted(self.batcher.batch_sizes.items())},
                "uptime_s": round(time.time() - self.started, 1)}  # fmt: skip

    # -- one connection = one episode stream
    async def handle(self, ws: ServerConnection) -> None:
        if self.connections >= self.max_connections:  # checked and counted with no await between: no race
            self.refused += 1
            log.warning("refused a connection from %s: %d connections already (--max-connections)", _peer(ws),
                        self.connections)  # fmt: skip
            reason = f"vla0 serve is at its --max-connections limit ({self.max_connections}): try again later"
            await ws.close(CloseCode.TRY_AGAIN_LATER, reason)
            return
        stream = EpisodeStream(self.ensemble)
        self.connections += 1
        log.info("connection from %s", _peer(ws))
        try:
            await ws.send(pack({"kind": "metadata", "metadata": self.metadata}))
            async for raw in ws:
                await ws.send(pack(await self.respond(stream, raw)))
        except ConnectionClosed:
            pass  # the client left, perhaps mid-request: its batch-mates get their replies regardless
        finally:
            self.connections -= 1
            log.info("connection from %s closed", _peer(ws))

    async def respond(self, stream: EpisodeStream, raw) -> dict:
        self.requests += 1
        request_id = None
        try:
            message = unpack(raw, self.limits)
            request_id = message.get("id")
            if not (request_id is None or (isinstance(request_id, int) and not isinstance(request_id, bool))):
                request_id = None
                raise WireError("'id' must be an integer")
            kind = message["kind"]
            reply = await self._dispatch(stream, kind, message)
        except UserError as e:
            self.errors += 1
            reply = {"kind": "error", "error": str(e)}
        except Exception as e:  # a bug: say so, keep serving
            self.errors += 1
            log.exception("request failed")
            reply = {"kind": "error", "error": f"internal error (logged by the server): {type(e).__name__}: {e}"}
        if request_id is not None:
            reply["id"] = request_id
        return reply

    async def _dispatch(self, stream: EpisodeStream, kind: str, message: dict) -> dict:
        if kind == "reset":
            stream.reset()
            return {"kind": "reset"}
        if kind == "metadata":
            return {"kind": "metadata", "metadata": self.metadata}
        if kind not in KINDS:
            raise WireError(f"unknown message kind {kind!r}; the server knows {', '.join(KINDS)}")
        obs = check_observation(message.get("obs"), self.metadata)
        decode = {"calls": 0, "repaired_calls": 0, "failed_calls": 0}
        if kind == "predict_chunk":
            steps = message.get("steps")
            horizon = self.metadata["horizon"]
            if steps is not None and (
                not isinstance(steps, int) or isinstance(steps, bool) or not 1 <= steps <= horizon
            ):
                raise WireError(f"'steps' must be an integer in 1..{horizon} (the horizon), got {steps!r}")
            result = await self.batcher.predict(obs, steps, stream.previous())
            stream.took(result.text)  # as the local Policy.predict_chunk: it drafts this stream's next chunk
            return {"kind": kind, "chunk": np.asarray(result.actions), **_counts(result)}
        if stream.needs_chunk:
            result = await self.batcher.predict(obs, self.act_steps, stream.previous())
            stream.give(result.actions, result.text)
            decode = _counts(result)
        return {"kind": kind, "action": np.asarray(stream.act(obs)), **decode}

    async def serve(self, host: str, port: int, ready: threading.Event | None = None, bound: list | None = None):
        """Serve until cancelled. ``bound`` receives the (host, port) actually bound (port 0 = any free one)."""
        check_bind(host, self.token)
        worker = asyncio.create_task(self.batcher.run())
        try:
            async with serve(self.handle, host, port, process_request=self.process_request, compression=None,
                             max_size=self.max_message, max_queue=MAX_QUEUE) as server:  # fmt: skip
                address = server.sockets[0].getsockname()[:2]
                if bound is not None:
                    bound.append(address)
                log.info("serving %s on %s (max batch %d, %s)", self.metadata.get("model"), ws_url(*address),
                         self.batcher.max_batch, "token required" if self.token else "no token")  # fmt: skip
                log.info("at most %d connections, %d requests waiting for the model, %d bytes a message",
                         self.max_connections, self.batcher.max_pending, self.max_message)  # fmt: skip
                if ready is not None:
                    ready.set()
                await asyncio.Future()  # until cancelled
        finally:
            worker.cancel()


def _counts(result: ChunkResult) -> dict:
    """A reply's counters for one predicted chunk (the wire's names: ``calls`` counts chunks)."""
    return {"calls": 1, "repaired_calls": int(result.repaired), "failed_calls": int(result.failed)}


def _peer(connection) -> str:
    address = getattr(connection, "remote_address", None)
    return f"{address[0]}:{address[1]}" if address else "?"


class ServerThread:
    """A ``PolicyServer`` on its own event loop in a background thread: ``with ServerThread(s) as t: t.url``."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        self.server, self.host, self.port = server, host, port
        self.loop: asyncio.AbstractEventLoop | None = None
        self.thread: threading.Thread | None = None
        self._task = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port)

    def start(self) -> ServerThread:
        ready, bound = threading.Event(), []

        def main():
            self.loop = asyncio.new_event_loop()
            self._task = self.loop.create_task(self.server.serve(self.host, self.port, ready, bound))
            try:
                self.loop.run_until_complete(self._task)
            except asyncio.CancelledError:
                pass
            except BaseException as e:  # e.g. the port is taken: re-raised by start()
                self._error = e
                ready.set()
            finally:
                self.loop.close()

        self.thread = threading.Thread(target=main, name="vla0-serve", daemon=True)
        self.thread.start()
        ready.wait()
        if self._error is not None:
            raise self._error
        self.port = bound[0][1]
        return self

    def stop(self) -> None:
        if self.loop is not None and self.thread.is_alive():
            self.loop.call_soon_threadsafe(self._task.cancel)
            self.thread.join(timeout=30)

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def check_listen(host: str, port: int) -> None:
    """Bind and release the address once (as the server will, SO_REUSEADDR): a taken port or a
    foreign address is refused before minutes of loading weights."""
    import socket

    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        for family, kind, proto, _, address in infos:
            with socket.socket(family, kind, proto) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                if family == socket.AF_INET6 and hasattr(socket, "IPPROTO_IPV6"):
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)  # as asyncio binds
                sock.bind(address)
    except OSError as e:
        raise UserError(f"cannot listen on {host_port(host, port)}: {e.strerror or e}") from None
