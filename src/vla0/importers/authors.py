"""The authors' released LIBERO checkpoint -> a vla0 checkpoint (``vla0 import-authors``).

The release (hub ``ankgoyal/vla0-libero``, written by the authors' trainer) is a folder with
three parts, found wherever they sit below the folder given:

  model_last/         transformers ``save_pretrained`` of the fine-tuned Qwen2.5-VL and its processor
  dataset_stats.pkl   a pickle of {"out_ori_act": {"min": ndarray[D], "max": ndarray[D], ...}}
  config.yaml         the yacs dump of the training config (MODEL.QWEN.*, DATALOADER.ROBOVERSE.*)

(``model_last.pth`` beside them holds the optimizer state: not needed, never fetched.) They map
onto a ``PolicyConfig`` as follows; keys a dump lacks take the authors' yacs defaults:

  MODEL.QWEN.horizon, num_bins_actions      action.horizon, action.bins (H and B of the system prompt)
  MODEL.QWEN.original_action_dim            D of the system prompt, checked against the statistics
  out_ori_act min / max                     action.low / action.high (the codec)
  MODEL.QWEN.add_vision_id                  prompt.add_vision_id ("Picture 1:" even before one tiled image)
  MODEL.QWEN.tiled_rgb_imgs, num_cam        images.tile; num_cam checked against the cameras
  MODEL.QWEN.rgb_img_size, IMAGE.img_size   images.size (square)
  IMAGE.crop_img                            images.crop_scale (random crop in training, centre at evaluation)
  IMAGE.cam_list + the LeRobot mapping      images.cameras, in tile / prompt order
  IMAGE.*_aug, action_mask_aug_per          the training-only jitter and masking, recorded

``DATALOADER.ROBOVERSE.cfg_path`` names a file of the authors' repository, not of the release;
its values for LIBERO are recorded here as facts (``DATASET_CONFIGS``) and ``cfg_opts``
overrides them the way yacs does (``KEY:VALUE:KEY:VALUE``, values read as Python literals).
The ensembling is the paper's LIBERO setting (the authors' README command: a model call every
step, 8 chunks, version 1). A value the import cannot honour is refused, naming the key.

Nothing in the release runs: the pickle goes through an unpickler that admits only numpy
arrays, dtypes, scalars and builtin containers, and the YAML through ``yaml.safe_load``.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import pickle
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vla0.config import PolicyConfig
from vla0.errors import UserError, one_line
from vla0.importers.authors_config import CONFIG_YAML, MODEL_DIR, STATS_FILE, policy_config, read_config
from vla0.storage.filecopy import LINK_RISK, LINKED, REFLINKED, place
from vla0.storage.folders import blocking_file
from vla0.storage.lock import partial_path, remove_stale_partials

HUB_RELEASE = "ankgoyal/vla0-libero"
PARTS = {
    MODEL_DIR: "model_last/ (the VLM weights and processor)",
    STATS_FILE: "dataset_stats.pkl (the action statistics)",
    CONFIG_YAML: "config.yaml (the training config)",
}
# snapshot_download patterns: the three parts at the root or in any subfolder ("*" spans "/")
HUB_PATTERNS = [f"{MODEL_DIR}/*", f"*/{MODEL_DIR}/*", STATS_FILE, f"*/{STATS_FILE}", CONFIG_YAML, f"*/{CONFIG_YAML}"]
PROVENANCE_FILE = "authors_release.json"  # in the output: where it came from and a digest of the parts
MAX_STATS_BYTES = 1 << 20  # the release's pickle is 403 bytes
SEARCH_DEPTH = 3  # how far below SRC the parts are looked for

# -- the pickle ----------------------------------------------------------------------------
# (module, name) globals numpy writes into pickles of arrays: numpy 2 names numpy._core.*, numpy 1
# numpy.core.*; protocol 5 uses _frombuffer, protocols 0-2 write bytes through _codecs.encode and
# sets through their constructors. Anything else (os.system, builtins.eval, torch storages) is refused.
_NUMPY_CORE = {("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer")}
SAFE_GLOBALS = {(f"{p}.{m}", n) for p in ("numpy.core", "numpy._core") for m, n in _NUMPY_CORE} | {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("_codecs", "encode"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
}


class _Refused(Exception):
    pass


def _safe_global(module: str, name: str):
    if module.startswith("numpy.core.") or module.startswith("numpy._core."):
        sub = module.split(".", 2)[2]
        for prefix in ("numpy._core", "numpy.core"):  # the installed numpy's own module (no deprecation shim)
            try:
                return getattr(importlib.import_module(f"{prefix}.{sub}"), name)
            except (ImportError, AttributeError):
                continue
    return getattr(importlib.import_module(module), name)


class _StatsUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        module = "builtins" if module == "__builtin__" else module  # protocols 0-2 write Python 2's name
        if (module, name) not in SAFE_GLOBALS:
            raise _Refused(f"it needs the global {module}.{name}")
        return _safe_global(module, name)

    def persistent_load(self, pid):
        raise _Refused("it holds a persistent id (a torch storage?)")


def safe_unpickle(data: bytes, where: str):
    """A pickle of numpy arrays, dtypes, scalars and builtin containers; anything else is refused
    before it is called, so nothing in the file runs."""
    import io

    try:
        return _StatsUnpickler(io.BytesIO(data)).load()
    except _Refused as e:
        raise UserError(
            f"{where} was refused: {e}, and only numpy arrays, dtypes and builtin containers "
            "are admitted (nothing in it was run)"
        ) from None
    except Exception as e:  # truncated or corrupt streams raise anything from EOFError to IndexError
        raise UserError(f"{where} is not a readable pickle ({type(e).__name__}: {one_line(e)})") from None


def read_stats(path: Path) -> tuple[list[float], list[float]]:
    """dataset_stats.pkl -> (min, max) of the actions, per dimension."""
    size = path.stat().st_size
    if size > MAX_STATS_BYTES:
        raise UserError(f"{path} is {size} bytes: too large for action statistics (at most {MAX_STATS_BYTES})")
    stats = safe_unpickle(path.read_bytes(), str(path))
    shape = "{'out_ori_act': {'min': array, 'max': array, ...}}"
    if not isinstance(stats, dict) or "out_ori_act" not in stats:
        got = f"a dict with keys {sorted(map(str, stats))}" if isinstance(stats, dict) else type(stats).__name__
        raise UserError(f"{path} must hold {shape}, got {got}")
    act = stats["out_ori_act"]
    if not isinstance(act, dict) or not {"min", "max"} <= set(act):
        got = f"keys {sorted(map(str, act))}" if isinstance(act, dict) else type(act).__name__
        raise UserError(f"{path}: out_ori_act must hold 'min' and 'max' arrays, got {got}")
    out = []
    for key in ("min", "max"):
        arr = act[key]
        if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu" or arr.ndim != 1 or arr.size == 0:
            what = (
                f"array of dtype {arr.dtype} and shape {arr.shape}"
                if isinstance(arr, np.ndarray)
                else type(arr).__name__
            )
            raise UserError(f"{path}: out_ori_act[{key!r}] must be a 1-D numeric numpy array, got {what}")
        if not np.isfinite(arr).all():
            raise UserError(f"{path}: out_ori_act[{key!r}] holds NaN or infinite values: {arr.tolist()}")
        out.append([float(v) for v in arr])
    if len(out[0]) != len(out[1]):
        raise UserError(f"{path}: out_ori_act min has {len(out[0])} dimensions, max {len(out[1])}")
    return out[0], out[1]


@dataclass
class Release:
    folder: Path

    @property
    def model(self) -> Path:
        return self.folder / MODEL_DIR

    @property
    def stats(self) -> Path:
        return self.folder / STATS_FILE

    @property
    def config(self) -> Path:
        return self.folder / CONFIG_YAML


def _present(folder: Path) -> list[str]:
    return [p for p in PARTS if ((folder / p).is_dir() if p == MODEL_DIR else (folder / p).is_file())]


def _folders(root: Path, depth: int):
    yield root
    if depth == 0:
        return
    try:
        children = sorted(
            p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and p.name != MODEL_DIR
        )
    except OSError:
        return
    for child in children:
        yield from _folders(child, depth - 1)


def find_release(src: Path) -> Release:
    """The folder below ``src`` (``src`` itself first) that holds all three parts."""
    src = Path(src).expanduser()
    if not src.is_dir():
        raise UserError(f"{src} is not a folder: give the release folder ({', '.join(PARTS)}) or its hub id")
    if src.name == MODEL_DIR and (src / "config.json").is_file():
        src = src.parent  # pointed at model_last itself
    folders = list(_folders(src, SEARCH_DEPTH))
    complete = [f for f in folders if len(_present(f)) == len(PARTS)]
    if len(complete) > 1:
        raise UserError(f"{src} holds {len(complete)} releases ({', '.join(map(str, complete[:3]))}): give one of them")
    if complete:
        return Release(complete[0])
    best = max(folders, key=lambda f: len(_present(f)))  # the first (src) among equals
    missing = [PARTS[p] for p in PARTS if p not in _present(best)]
    raise UserError(f"{best} is not the authors' release: it lacks {'; '.join(missing)}")


def check_model_folder(model: Path) -> None:
    """model_last/ holds a full transformers model and its processor, not LoRA adapters."""
    from vla0.model.vlm import check_folder_files

    if (model / "adapter_config.json").is_file():
        raise UserError(f"{model} holds LoRA adapters (adapter_config.json), not the full weights: merge them first")
    check_folder_files(model)  # config.json, readable weights
    if not any((model / f).is_file() for f in ("preprocessor_config.json", "processor_config.json")):
        raise UserError(f"{model} has no image processor (preprocessor_config.json): the release saves its processor")
    if not any((model / f).is_file() for f in ("tokenizer.json", "tokenizer_config.json", "vocab.json")):
        raise UserError(f"{model} has no tokenizer (tokenizer.json): the release saves its processor")


def resolve_source(src: str, cache_dir: str | Path | None = None) -> Path:
    """A local folder, or a hub id fetched with huggingface_hub (only the three parts)."""
    path = Path(src).expanduser()
    if path.exists():
        return path
    if src.startswith((".", "/", "~")) or not re.fullmatch(r"[\w.-]+/[\w.-]+", src):
        raise UserError(f"{src} does not exist: give the release folder or its hub id ({HUB_RELEASE})")
    return fetch_release(src, cache_dir)


def fetch_release(repo_id: str, cache_dir: str | Path | None = None) -> Path:
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo_id, allow_patterns=HUB_PATTERNS, cache_dir=cache_dir))
    except Exception as e:  # offline, unknown repo, network or auth: whatever the hub raises, one line
        raise UserError(
            f"{repo_id} is not a local folder and could not be fetched from the Hugging Face hub "
            f"({type(e).__name__}: {one_line(e, 160)}); where you are online: hf download {repo_id} "
            f"--include '{MODEL_DIR}/*' --include {CONFIG_YAML} --include {STATS_FILE} --local-dir DIR, then "
            "vla0 import-authors DIR --out CKPT"
        ) from None


# -- writing the checkpoint ----------------------------------------------------------------
def release_digest(release: Release) -> str:
    """sha256 over config.yaml, the statistics and model_last (names, sizes, files under 64 MiB in full,
    the first MiB of larger ones): cheap on 7 GB of weights, and two different releases differ."""
    h = hashlib.sha256()
    files = [release.config, release.stats] + sorted(p for p in release.model.rglob("*") if p.is_file())
    for path in files:
        size = path.stat().st_size
        h.update(f"{path.relative_to(release.folder)}\0{size}\0".encode())
        with open(path, "rb") as f:
            h.update(f.read(size if size < 64 << 20 else 1 << 20))
    return h.hexdigest()


@dataclass
class ImportResult:
    out: Path
    config: PolicyConfig
    release: Release
    linked: int = 0
    copied: int = 0  # reflinks included: copies that share disk until written
    reflinked: int = 0
    already: bool = False  # OUT already was this import
    notes: list[str] = field(default_factory=list)


def _same_import(out: Path, digest: str, config: PolicyConfig) -> bool:
    try:
        prov = json.loads((out / PROVENANCE_FILE).read_text())
        return prov.get("digest") == digest and PolicyConfig.load(out).to_dict() == config.to_dict()
    except (OSError, ValueError, UserError):
        return False


def _check_processor(folder: Path, config: PolicyConfig, shown: Path) -> None:
    """The processor builds the prompt this config asks for (vision ids, pixel budget) before anything is published."""
    from transformers import AutoProcessor

    from vla0.model.encoder import SampleEncoder

    try:
        processor = AutoProcessor.from_pretrained(str(folder))
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise UserError(f"the processor in {MODEL_DIR}/ cannot be loaded: {one_line(e)}") from None
    try:
        SampleEncoder(processor, config)
    except UserError as e:  # it names the temporary folder the import is written into
        raise UserError(str(e).replace(str(folder), str(shown))) from None


def import_release(
    src: str, out: str | Path, copy: bool = False, cache_dir: str | Path | None = None, link: bool = False
) -> ImportResult:
    """Convert the release at ``src`` (folder or hub id) into the vla0 checkpoint ``out``, atomically.

    The weights are copied (reflinked where the file system can: ``vla0.storage.filecopy``), so a later save
    into ``out`` cannot change the release or the hub cache. ``link`` hard-links them instead and makes
    them read-only, the release's names too. ``copy=True`` asks for the default (old callers pass it)."""
    if copy and link:
        raise UserError("--copy and --link contradict each other: give one (copying is the default)")
    release = find_release(resolve_source(src, cache_dir))
    out = Path(out).expanduser()
    if out.resolve().is_relative_to(release.model.resolve()):  # its files would join the weights they link to
        raise UserError(
            f"--out {out} is inside the release's {MODEL_DIR}/ ({release.model}): choose a folder outside it"
        )
    check_model_folder(release.model)
    low, high = read_stats(release.stats)
    config = policy_config(read_config(release.config), low, high)
    digest = release_digest(release)
    result = ImportResult(out, config, release)
    if out.exists():
        if _same_import(out, digest, config):
            result.already = True
            return result
        if not out.is_dir() or any(out.iterdir()):
            raise UserError(f"{out} already exists and is not this import: give another --out (or remove it)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a file where a folder of the path should be, a folder that cannot be written
        blocker = blocking_file(out.parent)
        why = f"{blocker} is a file, not a folder" if blocker is not None else e.strerror or e
        raise UserError(f"cannot create {out}: {why}") from None
    remove_stale_partials(out)
    tmp = partial_path(out)
    try:
        for path in sorted(p for p in release.model.rglob("*") if p.is_file()):
            how = place(path, tmp / path.relative_to(release.model), link=link)
            result.linked += how == LINKED
            result.copied += how != LINKED
            result.reflinked += how == REFLINKED
        config.save(tmp)
        shutil.copyfile(release.config, tmp / "authors_config.yaml")  # the original, for the record
        (tmp / PROVENANCE_FILE).write_text(
            json.dumps(
                {"source": src, "release": str(release.folder), "digest": digest, "stats": {"min": low, "max": high}},
                indent=2,
            )
        )
        _check_processor(tmp, config, shown=release.model)
        if out.is_dir():
            out.rmdir()  # an empty folder given as --out
        os.replace(tmp, out)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if _same_import(out, digest, config):  # a concurrent import of the same release won the race
            result.already = True
            return result
        raise UserError(f"cannot write {out}: {e.strerror or e}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if result.linked:
        result.notes.append(f"{result.linked} file(s) of {out} are {LINKED} to {release.model}: {LINK_RISK}")
    penalty = _repetition_penalty(release.model)
    if penalty is not None:
        result.notes.append(
            f"{MODEL_DIR}/generation_config.json sets repetition_penalty {penalty}: the authors' "
            "transformers generate applied it to their greedy decoding"
        )
    frame = config.images.camera_shape
    if frame and round(frame[0] * config.images.crop_scale) != config.images.size:
        result.notes.append(
            "the crop is resized to the model's image size with antialiasing (the authors' "
            "bilinear resize has none): pixels differ slightly"
        )
    return result


def _repetition_penalty(model: Path) -> float | None:
    """The generation default that changes greedy decoding (Qwen's Instruct models ship one), if set."""
    try:
        value = json.loads((model / "generation_config.json").read_text()).get("repetition_penalty")
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, (int, float)) and value != 1 else None


def describe(result: ImportResult) -> str:
    """One summary line for the command line."""
    c = result.config
    cams = "+".join(c.images.cameras) + (" tiled" if c.images.tile else " separate")
    label = "on" if c.prompt.add_vision_id else "off"
    head = (
        f"{result.out} already is this import"
        if result.already
        else f"imported {result.release.folder} -> {result.out}"
    )
    reflinked = f" ({result.reflinked} as reflinks)" if result.reflinked else ""
    files = "" if result.already else f"; {result.linked} file(s) hard-linked, {result.copied} copied{reflinked}"
    return (
        f"{head}: H {c.action.horizon}, D {c.action.action_dim}, B {c.action.bins}, cameras {cams} at "
        f"{c.images.size}px, crop {c.images.crop_scale}, 'Picture N:' labels {label}, ensembling "
        f"{c.ensemble.mode} every {c.ensemble.execute_steps} step(s) over {c.ensemble.max_chunks} chunks{files}"
    )
