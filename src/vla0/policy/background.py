"""One chunk decoding in a worker thread: its whole timesteps as they are written, then its result.

A streaming ``Policy`` (``vla0.policy.local``) starts one per chunk: ``act`` returns as soon as
the timestep it executes is decoded, and the rest of the chunk goes on here while the caller
steps its simulator (torch releases the GIL inside its ops). Whatever needs the chunk next
joins it (``result``); ``reset`` cancels it (``cancel``). An error of the decode is kept and
raised, as one line, to the caller that joins.

This module knows threads, not models: it runs ``run(report)``, which calls ``report(actions)``
with the ``[k, D]`` actions of its first k timesteps each time k grows and returns a result
with ``.actions`` (``[steps, D]``, which begins with every reported row).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from vla0.errors import UserError, one_line


class Cancelled(Exception):
    """Raised in the worker, by its next report, once the chunk was cancelled."""


class DecodeFailed(UserError):
    """The chunk's decode raised in the worker thread; its message as one line (``from`` it: the traceback)."""


class BackgroundDecode:
    def __init__(self, run: Callable[[Callable[[np.ndarray], None]], object]):
        self._changed = threading.Condition()
        self._rows: np.ndarray | None = None  # [k, D]: the timesteps decoded so far
        self._done = self._cancelled = False
        self._result = self._error = None
        # not a daemon: the interpreter's exit waits for the chunk rather than killing it mid-op
        self._thread = threading.Thread(target=self._main, args=(run,), name="vla0-decode")
        self._thread.start()

    def _main(self, run) -> None:
        try:
            result, error = run(self._report), None
        except BaseException as e:  # kept for the caller that joins; nothing else would see it
            result, error = None, e
        with self._changed:
            self._result, self._error, self._done = result, error, True
            self._changed.notify_all()

    def _report(self, rows: np.ndarray) -> None:
        with self._changed:
            if self._cancelled:
                raise Cancelled
            self._rows = rows
            self._changed.notify_all()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    @property
    def ready(self) -> int:
        """Timesteps decoded so far."""
        rows = self._rows
        return 0 if rows is None else len(rows)

    def rows(self, k: int) -> np.ndarray:
        """The first ``k`` timesteps ``[k, D]``, as soon as they are decoded (a chunk that ended early:
        its result's, which the codec padded)."""
        with self._changed:
            self._changed.wait_for(lambda: self._done or self.ready >= k)
            if self.ready >= k:
                return self._rows[:k]
        return self.result().actions[:k]

    def result(self):
        """Wait for the end of the decode -> its result; its error, as one line."""
        self._thread.join()
        error = self._error
        if error is None:
            return self._result
        if isinstance(error, UserError):
            raise error
        raise DecodeFailed(f"decoding the chunk failed: {type(error).__name__}: {one_line(error)}") from error

    def cancel(self) -> None:
        """Stop the decode at its next report and wait for it; an error it met before is still raised."""
        with self._changed:
            self._cancelled = True
        self._thread.join()
        if not isinstance(self._error, Cancelled):
            self.result()
