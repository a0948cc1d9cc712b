"""What produced an evaluation folder: the identity recorded in its ``run.json``.

``checkpoint_identity`` (a checkpoint's path and a digest of its config and weights),
``policy_identity`` (a policy passed as an object: its name, ensembling, device and dtype),
and ``claim_folder``, which writes the identity on the first run and refuses a later run whose
identity differs, with the first field that differs, so that episodes of two policies are
never counted together.
"""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

from vla0.sim.results import EpisodeLog
from vla0.storage.folders import claim, identity_difference

IDENTITY_FILE = "run.json"
DIGEST_SAMPLE = 1 << 16  # bytes of weights read at three places per file: different training steps differ


def checkpoint_identity(folder: str | Path) -> dict:
    """A checkpoint's path and a digest of its config, its weights' headers (names, shapes,
    dtypes) and three small samples of each weights file: cheap, and two training steps differ."""
    if not Path(folder).expanduser().is_dir():
        return {"policy": str(folder)}  # a hub id: its name is all there is
    folder = Path(folder).expanduser().resolve()
    h = hashlib.sha256()
    for name in ("vla0_config.json", "model.safetensors.index.json", "adapter_config.json"):
        if (folder / name).is_file():
            h.update(name.encode() + (folder / name).read_bytes())
    for path in sorted(folder.glob("*.safetensors")):
        size = path.stat().st_size
        with open(path, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            h.update(path.name.encode() + f.read(min(n, size)))
            for at in (8 + n, (8 + n + size) // 2, max(8 + n, size - DIGEST_SAMPLE)):
                f.seek(at)
                h.update(f.read(DIGEST_SAMPLE))
    return {"policy": str(folder), "policy_digest": h.hexdigest()[:16]}


def policy_identity(policy) -> dict:
    """The name of a policy passed as an object (or a factory), its ensembling, and for a model
    policy where its weights live and in what precision (``model_placement``)."""
    one = policy if hasattr(policy, "act") else None
    name = getattr(policy, "__qualname__", None) or type(policy).__qualname__
    identity = {"policy": name}
    config = getattr(getattr(one, "ensembler", None), "config", None)
    if config is not None:
        identity.update(ensemble_identity(config))
    identity.update(model_placement(one))
    return identity


def model_placement(policy) -> dict:
    """``{"device": "cuda", "dtype": "bfloat16"}`` of a model policy, local or served (its
    ``metadata``, as ``vla0.policy.local.Policy.metadata`` and ``vla0 serve`` give it); {} for a scripted
    one. bf16 on a GPU and fp32 on a CPU decode different actions, so their episodes never share a
    folder. The device's type only: under torchrun every rank has its own cuda:N, and the shards must merge."""
    meta = getattr(policy, "metadata", None)
    if not isinstance(meta, dict) or "device" not in meta:
        return {}
    return {"device": meta["device"], "dtype": meta.get("dtype")}


def ensemble_identity(config) -> dict:
    return {"ensemble": config.mode, "execute_steps": config.execute_steps, "max_chunks": config.max_chunks}


def claim_folder(out: Path, identity: dict) -> None:
    """Record ``identity`` in a folder without episodes yet; refuse a folder whose episodes something else made."""
    identity = json.loads(json.dumps(identity))  # tuples -> lists, as read back

    def refuse(old: dict, changed: list[str]) -> str:
        return f"{out} holds episodes made by another run: {identity_difference(old, identity, changed)}; use another --out"

    claim(
        out,
        identity,
        IDENTITY_FILE,
        refuse=refuse,
        empty=lambda folder: not EpisodeLog(folder).read(),
        missing=f"{out} holds episodes but no {IDENTITY_FILE}, so nothing says what produced them; use another --out",
    )
