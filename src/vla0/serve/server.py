"""``vla0 serve``: one checkpoint behind a websocket, for robots and simulator workers.

    server = PolicyServer(policy, token="s3cret", max_batch=8, extra={"policy_digest": ...})
    asyncio.run(server.serve("127.0.0.1", 8000))
    with ServerThread(server) as s: ...   # the same in a background thread (tests, benchmarks)

Each connection is one episode stream with its own ensembling state and its own previous
chunk (a ``ChunkPolicy`` per connection), which drafts its next chunk under ``--decode
speculative``: every row of a batched call is verified against its own stream's draft, so
the actions stay greedy's. The model is shared, behind one ``Batcher`` (``vla0.serve.batcher``):
while it runs, the asyncio loop keeps accepting messages, and every request waiting when the
model becomes free goes into the next call (up to ``max_batch``), so N robots share one GPU.

What a request may hold is bounded by the checkpoint (``vla0.serve.checks``); anything else is
answered ``{"kind": "error", "error": "..."}`` naming the problem; the connection stays open (a
message over the size limit closes it, code 1009). What the server holds is bounded too: at most
``max_connections`` connections (one more is closed with code 1013 and a reason saying so), at
most ``max_pending`` requests waiting for the model (a connection past it waits before its
request is queued, and reads nothing more meanwhile), and per connection one buffered message
besides the one being answered (``MAX_QUEUE``), each at most ``max_message_bytes``. Where it
listens and who may connect: ``vla0.serve.hosts``. The server knows no simulator and no robot.
Wire format: ``vla0.serve.wire`` and ``docs/serving.md``.

The names of ``vla0.serve.hosts``, ``vla0.serve.checks`` and ``vla0.serve.batcher`` are importable
from here too.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from http import HTTPStatus

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from vla0.errors import UserError
from vla0.policy.stream import ChunkResult, EpisodeStream  # an EpisodeStream per connection
from vla0.serve.batcher import Batcher
from vla0.serve.checks import MAX_IMAGE_SIDE, MAX_INSTRUCTION, MAX_STATE, check_observation
from vla0.serve.client import check_token
from vla0.serve.hosts import (  # noqa: F401  (listen_host, is_loopback, host_port, check_listen: re-exported)
    authorized,
    check_bind,
    check_listen,
    host_port,
    is_loopback,
    listen_host,
    ws_url,
)
from vla0.serve.wire import Limits, WireError, pack, unpack

log = logging.getLogger("vla0.serve")

HEALTH_PATH = "/healthz"
KINDS = ("reset", "act", "predict_chunk", "metadata")
MAX_CONNECTIONS = 64  # --max-connections by default
MAX_QUEUE = 1  # messages a connection buffers beyond the one being answered: a client sends one request at a time


class PolicyServer:
    """A policy (anything with ``predict_chunks`` and ``metadata``) behind a websocket."""

    def __init__(
        self,
        policy,
        *,
        token: str | None = None,
        max_batch: int = 8,
        extra: dict | None = None,
        max_connections: int | None = None,
        max_pending: int | None = None,
        max_message_bytes: int | None = None,
    ):
        """The limits, when None: ``MAX_CONNECTIONS``; two batches (``2 * max_batch``) pending; every
        camera at ``MAX_IMAGE_SIDE`` as float64 plus 1 MiB a message."""
        max_connections = MAX_CONNECTIONS if max_connections is None else max_connections
        max_pending = 2 * max_batch if max_pending is None else max_pending
        for flag, value in (
            ("--max-batch", max_batch),
            ("--max-connections", max_connections),
            ("--max-pending", max_pending),
        ):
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
        self.metadata = {
            **policy.metadata,
            **(extra or {}),
            "max_batch": max_batch,
            "limits": {
                "max_image_side": MAX_IMAGE_SIDE,
                "max_state": MAX_STATE,
                "max_instruction": MAX_INSTRUCTION,
                "max_message_bytes": self.max_message,
                "max_connections": max_connections,
                "max_pending": max_pending,
            },
        }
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
            if not authorized(got, self.token):
                log.warning(
                    "refused a connection from %s: %s token", _peer(connection), "missing" if got is None else "wrong"
                )
                return connection.respond(HTTPStatus.UNAUTHORIZED, "vla0 serve: missing or wrong token\n")
        return None

    def health(self) -> dict:
        return {
            "status": "ok",
            "connections": self.connections,
            "refused_connections": self.refused,
            "requests": self.requests,
            "errors": self.errors,
            "batches": {str(k): v for k, v in sorted(self.batcher.batch_sizes.items())},
            "uptime_s": round(time.time() - self.started, 1),
        }

    # -- one connection = one episode stream
    async def handle(self, ws: ServerConnection) -> None:
        if self.connections >= self.max_connections:  # checked and counted with no await between: no race
            self.refused += 1
            log.warning(
                "refused a connection from %s: %d connections already (--max-connections)", _peer(ws), self.connections
            )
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
            async with serve(
                self.handle,
                host,
                port,
                process_request=self.process_request,
                compression=None,
                max_size=self.max_message,
                max_queue=MAX_QUEUE,
            ) as server:
                address = server.sockets[0].getsockname()[:2]
                if bound is not None:
                    bound.append(address)
                log.info(
                    "serving %s on %s (max batch %d, %s)",
                    self.metadata.get("model"),
                    ws_url(*address),
                    self.batcher.max_batch,
                    "token required" if self.token else "no token",
                )
                log.info(
                    "at most %d connections, %d requests waiting for the model, %d bytes a message",
                    self.max_connections,
                    self.batcher.max_pending,
                    self.max_message,
                )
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
