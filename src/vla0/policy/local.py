"""A VLA-0 checkpoint as a policy: numpy observations in, numpy actions out.

    policy = Policy.from_pretrained("runs/x/checkpoints/last")
    policy.reset()
    action = policy.act(obs)            # [D], ensembled, model called every execute_steps steps
    chunk = policy.predict_chunk(obs)   # [H, D], one model call
    first = policy.predict_chunk(obs, steps=1)  # [1, D]: only the first timestep is generated
    rows = policy.predict_chunks([obs_a, obs_b])  # one batched call: a ChunkResult per observation
    rows[0].actions, rows[0].text, rows[0].stats  # [H, D], the model's text, what decoding it cost
    for action in policy.stream(obs):   # [D] each, the chunk's own, as soon as its D numbers are decoded
        ...

The checkpoint folder holds the weights, the processor and ``vla0_config.json`` (codec
statistics, horizon, cameras, image crop, prompt options, decoding constraint): nothing else is needed.
``decode="speculative"`` drafts each chunk from the previous one of the same episode (kept here,
cleared by ``reset``); its actions are those of ``greedy`` (``docs/decoding.md``).

``streaming=True``: ``act`` returns as soon as the action it executes is decoded (the new chunk's
first timestep, ensembled with the stored predictions) and the rest of the chunk is decoded in a
worker thread (``vla0.policy.background``) while the caller steps its simulator. Every later call
(``act``, ``predict_chunk``, ``stream``, reading a counter or ``previous_text``) first waits for
it; ``reset`` cancels it. The actions are those of ``streaming=False``, to the bit.

The policy counts what it predicted: ``chunks`` (one per row of ``predict_chunks``),
``repaired_calls`` / ``failed_calls`` (rows whose text needed repair / held no action) and the
decode counters of ``DECODE_COUNTERS`` (``vla0.model.stats``: model_calls, generated_tokens, ...).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from vla0.config import PolicyConfig
from vla0.errors import UserError, check_choice
from vla0.keys import SCHEMA_VERSION
from vla0.model.decode import DECODES
from vla0.model.devices import as_device, auto_dtype
from vla0.model.stats import DECODE_COUNTERS  # noqa: F401  (also imported from here)
from vla0.model.vlm import VLA0Model
from vla0.moved import REMOVED_IN
from vla0.policy.background import BackgroundDecode
from vla0.policy.observations import as_observation
from vla0.policy.stream import ChunkPolicy, ChunkResult, ZeroPolicy  # noqa: F401  (re-exported)
from vla0.recipe.codec import DecodeResult
from vla0.recipe.ensemble import EnsembleConfig, check_execute_steps


def placement(model: VLA0Model) -> dict:
    """``{"device": "cuda", "dtype": "bfloat16"}``: where the weights live (the device's type: every
    torchrun rank has its own cuda:N) and in what precision. bf16 on a GPU and fp32 on a CPU decode
    different actions, so an evaluation folder records it (``vla0.sim.identity.model_placement``)."""
    parameter = next(model.vlm.parameters())
    return {"device": parameter.device.type, "dtype": str(parameter.dtype).removeprefix("torch.")}


class _AfterBackground:
    """An attribute of ``Policy`` whose reading first waits for the chunk decoding in the background:
    a counter counts that chunk, ``previous_text`` is its text."""

    def __init__(self, name: str):
        self.key = f"_{name}"

    def __get__(self, policy, owner=None):
        if policy is None:
            return self
        policy.wait()
        return policy.__dict__[self.key]

    def __set__(self, policy, value) -> None:
        policy.__dict__[self.key] = value


class Policy(ChunkPolicy):
    def __init__(
        self,
        model: VLA0Model,
        ensemble: EnsembleConfig | None = None,
        decode: str = "greedy",
        streaming: bool = False,
        compile: bool = False,
    ):
        ensemble = ensemble or model.config.ensemble
        horizon = model.config.action.horizon
        check_execute_steps(ensemble.execute_steps, horizon)
        # the chunk decoding in the background, and what its end does (streaming)
        self._pending: tuple[BackgroundDecode, Callable[[ChunkResult], None]] | None = None
        super().__init__(ensemble)
        self.model = model
        self.streaming = bool(streaming)
        self._last: list[ChunkResult] = []  # the last call's rows: only for the deprecated last_* names
        self.chunks = 0  # chunks predicted: rows of predict_chunks calls
        self.repaired_calls = 0
        self.failed_calls = 0
        self.decode = check_choice("decode", decode, DECODES)
        self.compile = bool(compile)  # torch.compile the decode forwards (vla0.model.decode_static)
        for name in DECODE_COUNTERS:
            setattr(self, name, 0)

    @classmethod
    def from_pretrained(
        cls,
        folder: str | Path,
        ensemble: EnsembleConfig | None = None,
        device: str | torch.device | None = None,
        dtype=None,
        decode: str = "greedy",
        constraint: str | None = None,
        compile: bool = False,
        streaming: bool = False,
    ) -> Policy:
        """``device`` (a string or ``torch.device``; default the GPU if there is one) and ``dtype`` (default
        bf16 on GPUs that have it natively, fp16 on older GPUs, float32 on the CPU: ``vla0.model.devices``);
        ``constraint`` (tokens, grammar) replaces the checkpoint's; ``decode`` is greedy or speculative;
        ``compile``: the decode forwards through ``torch.compile`` (``docs/decoding.md``);
        ``streaming``: ``act`` returns once its action is decoded (the module's docstring)."""
        folder = Path(folder).expanduser()
        if not folder.is_dir():
            raise UserError(f"checkpoint folder {folder} does not exist")
        config = PolicyConfig.load(folder)
        check_choice("decode", decode, DECODES)
        if constraint is not None:
            config = dataclasses.replace(config, constraint=constraint)
        device = as_device(device)
        dtype = auto_dtype(device) if dtype is None else dtype
        model = VLA0Model.from_pretrained(str(folder), config, dtype=dtype, device=device)
        return cls(model, ensemble, decode=decode, streaming=streaming, compile=compile)

    @property
    def config(self) -> PolicyConfig:
        return self.model.config

    @property
    def horizon(self) -> int:
        return self.config.action.horizon

    @property
    def action_dim(self) -> int:
        return self.model.codec.action_dim

    @property
    def cameras(self) -> list[str]:
        return list(self.config.images.cameras)

    @property
    def metadata(self) -> dict:
        """What a caller needs to drive this policy; ``vla0 serve`` sends it on connect (``docs/serving.md``)."""
        c = self.config
        return {
            "schema": SCHEMA_VERSION,
            "model": c.model,
            "horizon": self.horizon,
            "action_dim": self.action_dim,
            "cameras": self.cameras,
            "image_size": c.images.size,
            "tile": c.images.tile,
            "camera_shape": list(c.images.camera_shape) if c.images.camera_shape else None,
            "use_instruction": True,
            "use_state": c.prompt.use_state,
            "state_dim": len(c.prompt.state_low) if c.prompt.use_state and c.prompt.state_low else None,
            "ensemble": dataclasses.asdict(self.ensembler.config),
            "decode": self.decode,
            "constraint": c.constraint,
            **placement(self.model),
        }

    def with_ensemble(self, **changes) -> Policy:
        """The same model with other ensembling settings (shares the weights)."""
        try:
            ensemble = dataclasses.replace(self.ensembler.config, **changes)
        except (TypeError, ValueError) as e:
            raise UserError(f"ensemble settings {changes}: {e}") from e
        return Policy(self.model, ensemble, decode=self.decode, streaming=self.streaming, compile=self.compile)

    def predict_chunks(
        self, observations: list[dict], steps: int | None = None, previous: list[tuple[str | None, int]] | None = None
    ) -> list[ChunkResult]:
        """Batched, one decode call: a ``ChunkResult`` per observation, in order: its ``[steps, D]``
        chunk (default ``[H, D]``), the text the model wrote, its ``DecodeStats`` and the codec's
        reading (``decoded``: repairs). An observation is vla0's dict or LeRobot's flat form
        (``vla0.policy.observations``). ``previous[i]`` (observation i's previous chunk text, timesteps
        executed since) drafts speculative decoding: a caller keeps each row's ``text`` for its next call."""
        self.wait()
        preds = self.model.predict_chunks(
            [as_observation(o) for o in observations],
            steps=steps,
            decode=self.decode,
            previous=previous,
            compile=self.compile,
        )
        return self._counted([ChunkResult(p.decoded.actions, p.text, p.stats, p.decoded) for p in preds])

    def _counted(self, results: list[ChunkResult]) -> list[ChunkResult]:
        for r in results:
            self.chunks += 1
            self.repaired_calls += r.repaired
            self.failed_calls += r.failed
            for name in DECODE_COUNTERS:
                setattr(self, name, getattr(self, name) + getattr(r.stats, name))
        self._last = results
        return results

    def predict_chunk(self, obs: dict, steps: int | None = None) -> np.ndarray:
        """One model call: ``[H, D]``, or only the first ``steps`` timesteps ``[steps, D]`` (fewer tokens).
        Drafted from this episode's previous chunk, shifted by the actions executed since (the
        ensembling's ``execute_steps`` when ``act`` was not used)."""
        self.wait()
        (result,) = self.predict_chunks([obs], steps=steps, previous=[self.previous()])
        self.took(result.text)
        return result.actions

    # -- streaming
    def stream(self, obs: dict, steps: int | None = None) -> Iterator[np.ndarray]:
        """``predict_chunk(obs, steps)``'s actions one by one, each ``[D]`` as soon as its D numbers are
        decoded (the chunk's own, not ensembled). Leaving the loop early lets the rest of the chunk
        decode in the background; the policy's next call waits for it."""
        self.wait()
        job = self._start(obs, steps, lambda result: self.took(result.text))
        for k in range(self.horizon if steps is None else steps):
            yield self._rows(job, k + 1)[k]
        if self._pending is not None and self._pending[0] is job:
            self.wait()

    def act(self, obs: dict) -> np.ndarray:  # [D]
        """``ChunkPolicy.act``; streaming, a new chunk's first action returns as soon as it is decoded."""
        self.wait()
        if not self.streaming or self._queue:
            return super().act(obs)
        job = self._start(obs, self.act_steps(), self._queue_rest)
        return self.ensembler.preview(self._rows(job, 1))[0]

    def _queue_rest(self, result: ChunkResult) -> None:
        """The streamed chunk is whole: ``act``'s bookkeeping, as if it had been decoded before it acted."""
        self._queue = list(self.ensembler.add(result.actions))[1:]  # the first was returned
        self.took(result.text)
        self.executed = 1

    @property
    def needs_chunk(self) -> bool:
        self.wait()
        return super().needs_chunk

    def wait(self) -> None:
        """Wait for the chunk decoding in the background, if any, and account it: its actions queued
        for ``act``, its text drafting the next chunk, its counts. Raises its error (one line)."""
        if self._pending is None:
            return
        (job, then), self._pending = self._pending, None
        then(self._counted([job.result()])[0])

    def reset(self) -> None:
        """A new episode: the chunk decoding in the background, if any, is cancelled (an error it
        met before is raised, after the reset)."""
        pending, self._pending = self._pending, None
        super().reset()
        if pending is not None:
            pending[0].cancel()

    def _start(self, obs: dict, steps: int | None, then: Callable[[ChunkResult], None]) -> BackgroundDecode:
        """Decode ``obs``'s chunk in the background, drafted from this episode's previous chunk;
        ``then(result)`` runs when the policy next waits for it."""
        obs, previous = as_observation(obs), [self.previous()]

        def run(report) -> ChunkResult:
            (p,) = self.model.predict_chunks(
                [obs],
                steps=steps,
                decode=self.decode,
                previous=previous,
                compile=self.compile,
                on_steps=lambda i, rows: report(rows),
            )
            return ChunkResult(p.decoded.actions, p.text, p.stats, p.decoded)

        job = BackgroundDecode(run)
        self._pending = job, then
        return job

    def _rows(self, job: BackgroundDecode, k: int) -> np.ndarray:
        try:
            return job.rows(k)
        except Exception:  # the decode failed: nothing of it is kept
            if self._pending is not None and self._pending[0] is job:
                self._pending = None
            raise

    def act_steps(self) -> int | None:
        """Without ensembling, a call needs only the timesteps it will execute (one-step decoding)."""
        e = self.ensembler.config
        return e.execute_steps if e.mode == "none" and e.execute_steps < self.horizon else None

    # -- the names of vla0 0.1, kept (with a DeprecationWarning) until vla0 REMOVED_IN
    @property
    def calls(self) -> int:
        """Deprecated: ``chunks`` (it always counted chunks, one per row of a ``predict_chunks`` call)."""
        _renamed("Policy.calls", "Policy.chunks (the number of chunks predicted)")
        return self.chunks

    @calls.setter
    def calls(self, value: int) -> None:
        _renamed("Policy.calls", "Policy.chunks (the number of chunks predicted)")
        self.chunks = value

    @property
    def last_results(self) -> list[DecodeResult]:
        _renamed("Policy.last_results", "the .decoded of each ChunkResult predict_chunks returns")
        return [r.decoded for r in self._last]

    @property
    def last_texts(self) -> list[str]:
        _renamed("Policy.last_texts", "the .text of each ChunkResult predict_chunks returns")
        return [r.text for r in self._last]

    @property
    def last_stats(self) -> list:
        _renamed("Policy.last_stats", "the .stats of each ChunkResult predict_chunks returns")
        return [r.stats for r in self._last]

    @property
    def last_decode(self) -> DecodeResult | None:
        _renamed("Policy.last_decode", "the .decoded of the ChunkResult predict_chunks returns")
        return self._last[-1].decoded if self._last else None

    @property
    def last_text(self) -> str | None:
        _renamed(
            "Policy.last_text",
            "the .text of the ChunkResult predict_chunks returns (after act or predict_chunk: policy.previous_text)",
        )
        return self._last[-1].text if self._last else None


for _name in ("chunks", "repaired_calls", "failed_calls", "previous_text", *DECODE_COUNTERS):
    setattr(Policy, _name, _AfterBackground(_name))
del _name


def _renamed(old: str, new: str) -> None:
    warnings.warn(
        f"{old} is deprecated: use {new}; the old name goes in vla0 {REMOVED_IN}", DeprecationWarning, stacklevel=3
    )
