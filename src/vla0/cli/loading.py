"""A policy from what a user names: a checkpoint folder, or a served policy (``ws://HOST:PORT``),
with the identity an evaluation folder records of it. Used by ``vla0 eval`` and ``vla0 serve``.

``load_checkpoint(path, flags)`` and ``load_served(url, flags)`` read the overrides from any object
with the attributes ``ensemble``, ``execute_steps``, ``max_chunks`` (and ``decode``, ``constraint``,
``token``), such as the command line's ``argparse.Namespace``.
"""

from __future__ import annotations

from pathlib import Path

from vla0.errors import UserError


def checkpoint_folder(path: str, flag: str) -> Path:
    """``path`` if it may be a checkpoint; for a run folder or a LeRobot policy folder, a UserError
    naming the checkpoint inside it (``PolicyConfig.load`` says what else is wrong)."""
    from vla0.config import not_a_checkpoint
    from vla0.keys import CONFIG_FILE

    folder = Path(path).expanduser()
    if not folder.is_dir():
        why = "it is a file" if folder.exists() else "it does not exist"
        raise UserError(f"{flag} {path} is not a checkpoint folder ({why})")
    if not (folder / CONFIG_FILE).is_file():
        raise not_a_checkpoint(path)
    return folder


def is_served(spec: str) -> bool:
    return spec.startswith(("ws://", "wss://"))


def load_served(url: str, args):
    """A policy served by ``vla0 serve`` and the identity the runner records: the URL, the served
    checkpoint and its digest, and the server's ensembling (so a folder made through one served
    checkpoint refuses another). ``(client, identity)``."""
    from vla0.recipe.ensemble import EnsembleConfig
    from vla0.serve.client import PolicyClient
    from vla0.sim.identity import ensemble_identity

    for flag in ("ensemble", "execute_steps", "max_chunks"):
        if getattr(args, flag, None) is not None:
            raise UserError(
                f"--{flag.replace('_', '-')}: a served policy ensembles on the server; give the flag to vla0 serve"
            )
    client = PolicyClient(url, token=getattr(args, "token", None))
    meta = client.metadata
    identity = {"policy": url, "policy_digest": meta.get("policy_digest"), "served_checkpoint": meta.get("checkpoint")}
    return client, {**identity, **ensemble_identity(EnsembleConfig(**meta["ensemble"]))}


class ServedFactory:
    """A served policy for ``--num-envs`` > 1: every simulator process opens its own connection on
    first use (one episode stream each; the server batches their requests). A ``task -> policy``
    factory, so the runner sends it to the workers rather than batching here."""

    def __init__(self, client):
        self.url, self.token, self.metadata = client.url, client.token, client.metadata
        self._client = client  # the main process's, until the factory is sent to a worker

    def __call__(self, task: str):
        if self._client is None:
            from vla0.serve.client import PolicyClient

            self._client = PolicyClient(self.url, token=self.token)
        return self._client

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_client": None}


def served_for(policy, spec: str, num_envs: int):
    """``policy`` itself, or for a served one run in several simulator processes a ``ServedFactory``."""
    return ServedFactory(policy) if is_served(spec) and num_envs > 1 else policy


def load_checkpoint(path: str | Path, args, check=None, device: str | None = None):
    """A checkpoint as a policy, with the ensembling flags of ``args`` over its own, and the
    identity the runner records: ``(policy, identity)``. ``check(config)`` may refuse the
    checkpoint before its weights are loaded."""
    import dataclasses

    from vla0.config import PolicyConfig
    from vla0.policy.local import Policy  # the model stack, loaded only for a real checkpoint
    from vla0.sim.identity import checkpoint_identity, ensemble_identity

    path = Path(path).expanduser()
    config = PolicyConfig.load(path)
    if check is not None:
        check(config)
    flags = (("mode", args.ensemble), ("execute_steps", args.execute_steps), ("max_chunks", args.max_chunks))
    try:
        ensemble = dataclasses.replace(config.ensemble, **{k: v for k, v in flags if v is not None})
    except ValueError as e:
        raise UserError(str(e)) from None
    decode, constraint = getattr(args, "decode", "greedy"), getattr(args, "constraint", None)
    device = device or launcher_device()
    compile = getattr(args, "compile", False)
    policy = Policy.from_pretrained(
        path, ensemble=ensemble, device=device, decode=decode, constraint=constraint, compile=compile
    )
    identity = {**checkpoint_identity(path), **ensemble_identity(ensemble)}
    if constraint not in (None, config.constraint):  # the checkpoint's own is in its digest; decode changes nothing
        identity["constraint"] = constraint
    return policy, identity


def launcher_device() -> str | None:
    """Under torchrun each rank is one shard: it takes its own GPU (LOCAL_RANK), not all cuda:0."""
    import os

    import torch

    local = os.environ.get("LOCAL_RANK")
    return f"cuda:{local}" if local is not None and local.isdigit() and torch.cuda.is_available() else None


def trained_image_size(policy) -> int | None:
    """The side of the frames the checkpoint was trained on (``camera_shape`` of its metadata), if known."""
    shape = (getattr(policy, "metadata", None) or {}).get("camera_shape")
    return int(shape[0]) if shape else None
