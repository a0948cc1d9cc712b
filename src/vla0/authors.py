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

import ast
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

from vla0.config import ActionConfig, MaskingConfig, PolicyConfig, PromptConfig
from vla0.ensemble import EnsembleConfig
from vla0.errors import UserError, one_line
from vla0.filecopy import LINK_RISK, LINKED, REFLINKED, place
from vla0.folders import blocking_file
from vla0.images import ImageConfig
from vla0.lock import partial_path, remove_stale_partials

HUB_RELEASE = "ankgoyal/vla0-libero"
MODEL_DIR, STATS_FILE, CONFIG_YAML = "model_last", "dataset_stats.pkl", "config.yaml"
PARTS = {MODEL_DIR: "model_last/ (the VLM weights and processor)", STATS_FILE: "dataset_stats.pkl (the action "
         "statistics)", CONFIG_YAML: "config.yaml (the training config)"}  # fmt: skip
# snapshot_download patterns: the three parts at the root or in any subfolder ("*" spans "/")
HUB_PATTERNS = [f"{MODEL_DIR}/*", f"*/{MODEL_DIR}/*", STATS_FILE, f"*/{STATS_FILE}", CONFIG_YAML, f"*/{CONFIG_YAML}"]
PROVENANCE_FILE = "authors_release.json"  # in the output: where it came from and a digest of the parts
MAX_STATS_BYTES = 1 << 20  # the release's pickle is 403 bytes
SEARCH_DEPTH = 3  # how far below SRC the parts are looked for

# -- the authors' settings, as facts -------------------------------------------------------
# rv_train/configs.py defaults of the keys that shape the policy (a dump has them all)
QWEN_DEFAULTS = {
    "action_type": "original", "original_action_dim": 4, "horizon": 8, "history": 1,
    "qwen_model_id": "Qwen/Qwen2.5-VL-3B-Instruct", "use_lora": True, "num_cam": 1, "rgb_input": True,
    "rgb_img_size": [84, 84], "add_vision_id": False, "tiled_rgb_imgs": False, "num_bins_actions": 1000,
    "action_mask_aug_per": 0.1,
}  # fmt: skip
QWEN_IGNORED = {"use_qlora", "lora_config", "lora_rank", "use_flash_attention_2", "attention_dropout"}  # no effect
# roboverse/configs.py defaults, flattened
ROBOVERSE_DEFAULTS = {
    "unifier": "image", "datasets": ["lerobot"], "history": 5, "horizon": 5, "load_depth": False,
    "load_original_action": False, "IMAGE.cam_list": ["3p1"], "IMAGE.return_ee": False,
    "IMAGE.return_ori_act": False, "IMAGE.return_proprio": False, "IMAGE.crop_img": 1.0, "IMAGE.img_size": 0,
    "IMAGE.brightness_aug": 0.0, "IMAGE.contrast_aug": 0.0, "IMAGE.saturation_aug": 0.0, "IMAGE.hue_aug": 0.0,
    "LEROBOT.repo_id": "danaaubakirova/koch_test", "LEROBOT.le_cam_list": None, "LEROBOT.rv_cam_list": None,
    "LEROBOT.action_key": "action", "LEROBOT.state_key": "observation.state",
    "LEROBOT.convert_ori_act_to_delta_act": False, "LEROBOT.remove_noop_actions": False, "LEROBOT.fps": -1,
}  # fmt: skip
# the dataset configs of the authors' repository that a release may name, by file name
DATASET_CONFIGS = {
    "img_libero_aug.yaml": {
        "unifier": "image", "history": 1, "horizon": 8, "datasets": ["lerobot"],
        "LEROBOT.repo_id": "physical-intelligence/libero", "LEROBOT.action_key": "actions",
        "LEROBOT.state_key": "state", "IMAGE.crop_img": 1.0, "IMAGE.brightness_aug": 0.2,
        "IMAGE.contrast_aug": 0.2, "IMAGE.saturation_aug": 0.2, "IMAGE.hue_aug": 0.05, "IMAGE.return_ori_act": True,
    },
}  # fmt: skip
ROBOVERSE_CAMERAS = ["3p1", "3p2", "3p3", "wrist_left1", "wrist_right1"]  # LeRobot cameras are named these, in order
# LeRobot camera keys (meta/info.json order) and frame size of the datasets a release may be trained on
DATASET_CAMERAS = {"physical-intelligence/libero": (["image", "wrist_image"], [256, 256])}
PAPER_ENSEMBLE = EnsembleConfig(mode="v1", execute_steps=1, max_chunks=8)  # --action_horizon 1 --ensemble_prediction 8
AUTHORS_P_UNMASKED = 0.1  # their trainer leaves 10% of samples unmasked (not a config key)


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
        raise UserError(f"{where} was refused: {e}, and only numpy arrays, dtypes and builtin containers "
                        "are admitted (nothing in it was run)") from None  # fmt: skip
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


# -- config.yaml ---------------------------------------------------------------------------
def read_config(path: Path) -> dict:
    """config.yaml through ``yaml.safe_load``: a Python tag is one line, never an object."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except UnicodeDecodeError as e:
        raise UserError(f"{path} is not a text file ({e})") from None
    except yaml.constructor.ConstructorError as e:
        line = f", line {e.problem_mark.line + 1}" if e.problem_mark else ""
        raise UserError(f"{path}{line}: {e.problem} (read with yaml.safe_load: Python tags are refused, "
                        "nothing in the file runs)") from None  # fmt: skip
    except yaml.YAMLError as e:
        raise UserError(f"{path} is not valid YAML: {one_line(e)}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path} must hold a mapping (a yacs dump), got {type(data).__name__}")
    return data


def _check(value, kind: str, key: str):
    """A config value of the expected kind, or a UserError naming the key and the value."""
    ok = {"int": isinstance(value, int) and not isinstance(value, bool), "bool": isinstance(value, bool),
          "str": isinstance(value, str), "number": isinstance(value, (int, float)) and not isinstance(value, bool),
          "list": isinstance(value, (list, tuple))}[kind]  # fmt: skip
    if not ok:
        what = {"int": "an integer", "bool": "true or false", "str": "a string", "number": "a number", "list": "a list"}
        raise UserError(f"config.yaml: {key} must be {what[kind]}, got {value!r}")
    return list(value) if kind == "list" else value


def _unsupported(key: str, value, why: str) -> UserError:
    return UserError(f"config.yaml: {key} = {value!r} is not supported: {why}")


def _section(cfg: dict, *path: str) -> dict:
    node = cfg
    for i, name in enumerate(path):
        node = node.get(name, {}) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            raise UserError(f"config.yaml: {'.'.join(path[: i + 1])} must be a mapping, got {node!r}")
    return node


def _literal(text: str):
    """A cfg_opts value as yacs reads it: a Python literal, else the string itself."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        return text


def roboverse_settings(cfg: dict) -> dict:
    """The flattened roboverse dataset config the release was trained with: defaults, the named
    dataset config, then cfg_opts."""
    rv = _section(cfg, "DATALOADER", "ROBOVERSE")
    cfg_path = _check(rv.get("cfg_path", ""), "str", "DATALOADER.ROBOVERSE.cfg_path")
    name = cfg_path.replace("\\", "/").rsplit("/", 1)[-1]
    if name not in DATASET_CONFIGS:
        raise _unsupported("DATALOADER.ROBOVERSE.cfg_path", cfg_path, "it names a file of the authors' repository "
                           f"whose values vla0 does not know (known: {', '.join(DATASET_CONFIGS)})")  # fmt: skip
    settings = {**ROBOVERSE_DEFAULTS, **DATASET_CONFIGS[name]}
    opts = _check(rv.get("cfg_opts", ""), "str", "DATALOADER.ROBOVERSE.cfg_opts")
    items = opts.split(":") if opts else []
    if len(items) % 2:
        raise _unsupported("DATALOADER.ROBOVERSE.cfg_opts", opts, "it must be KEY:VALUE pairs separated by ':'")
    for key, text in zip(items[::2], items[1::2]):
        if key not in ROBOVERSE_DEFAULTS:
            raise _unsupported("DATALOADER.ROBOVERSE.cfg_opts", opts, f"{key!r} is not a roboverse option")
        settings[key] = _literal(text)
    return settings


def _image_size(value) -> int:
    """MODEL.QWEN.rgb_img_size ([224, 224], (224, 224) or "224,224") -> the side of a square image."""
    sides = [int(s) for s in re.findall(r"\d+", value)] if isinstance(value, str) else value
    if isinstance(sides, int) and not isinstance(sides, bool):
        sides = [sides, sides]
    if not (isinstance(sides, (list, tuple)) and len(sides) == 2 and all(type(s) is int and s > 0 for s in sides)):
        raise _unsupported("MODEL.QWEN.rgb_img_size", value, "it must be two positive integers (height, width)")
    if sides[0] != sides[1]:
        raise _unsupported("MODEL.QWEN.rgb_img_size", value, "vla0 feeds square camera images")
    return sides[0]


def _cameras(rv: dict) -> tuple[list[str], list[int] | None]:
    """IMAGE.cam_list (roboverse names) -> the LeRobot camera keys, in the order the model saw them."""
    repo = rv["LEROBOT.repo_id"]
    known, frame = DATASET_CAMERAS.get(repo, (None, None))
    le = rv["LEROBOT.le_cam_list"]
    le = known if le is None else _check(le, "list", "LEROBOT.le_cam_list")
    if le is None:
        raise _unsupported(
            "roboverse LEROBOT.repo_id", repo, "its camera order is not known here: give LEROBOT.le_cam_list"
        )
    rvn = rv["LEROBOT.rv_cam_list"]
    rvn = ROBOVERSE_CAMERAS[: len(le)] if rvn is None else _check(rvn, "list", "LEROBOT.rv_cam_list")
    if len(rvn) != len(le):
        raise _unsupported(
            "roboverse LEROBOT.rv_cam_list", rvn, f"it must name as many cameras as LEROBOT.le_cam_list {le}"
        )
    mapping = dict(zip(rvn, le))
    chosen = _check(rv["IMAGE.cam_list"], "list", "IMAGE.cam_list")
    missing = [c for c in chosen if c not in mapping]
    if missing or not chosen:
        raise _unsupported(
            "roboverse IMAGE.cam_list", chosen, f"the dataset's cameras are {mapping} (roboverse -> LeRobot)"
        )
    return [mapping[c] for c in chosen], frame


def policy_config(cfg: dict, low: list[float], high: list[float]) -> PolicyConfig:
    """The release's config.yaml and statistics -> the vla0 ``PolicyConfig`` it was trained as."""
    exp_model = _section(cfg, "EXP").get("MODEL", "qwen")
    if exp_model != "qwen":
        raise _unsupported("EXP.MODEL", exp_model, "only the authors' Qwen actor ('qwen') is a VLA-0 checkpoint")
    given = _section(cfg, "MODEL", "QWEN")
    unknown = sorted(set(given) - set(QWEN_DEFAULTS) - QWEN_IGNORED)
    if unknown:
        raise _unsupported(f"MODEL.QWEN.{unknown[0]}", given[unknown[0]], "an option this import does not know; it "
                           "may change what the model sees")  # fmt: skip
    q = {**QWEN_DEFAULTS, **given}
    key = "MODEL.QWEN."
    for name, want, why in (("action_type", "original", "only the dataset's own actions are supported"),
                            ("history", 1, "vla0 feeds the current frame only"),
                            ("rgb_input", True, "a VLA-0 policy reads camera images"),
                            ("use_lora", False, "model_last then holds LoRA adapters, not the full weights")):  # fmt: skip
        if q[name] != want:
            raise _unsupported(key + name, q[name], why)
    horizon = _check(q["horizon"], "int", key + "horizon")
    bins = _check(q["num_bins_actions"], "int", key + "num_bins_actions")
    dims = _check(q["original_action_dim"], "int", key + "original_action_dim")
    if dims != len(low):
        raise UserError(f"config.yaml: MODEL.QWEN.original_action_dim = {dims}, but {STATS_FILE} has statistics "
                        f"for {len(low)} action dimensions")  # fmt: skip
    size = _image_size(q["rgb_img_size"])
    rv = roboverse_settings(cfg)
    for name, want, why in (("unifier", "image", "the authors' image unifier"), ("history", 1, "one frame only"),
                            ("IMAGE.return_ee", False, "end-effector targets are not the dataset's actions"),
                            ("LEROBOT.convert_ori_act_to_delta_act", False,
                             "the model then writes actions relative to the last one")):  # fmt: skip
        if rv[name] != want:
            raise _unsupported(f"roboverse {name}", rv[name], why)
    if rv["horizon"] != horizon:
        raise _unsupported("roboverse horizon", rv["horizon"], f"the dataset's horizon must equal MODEL.QWEN.horizon "
                           f"{horizon} (set horizon:{horizon} in DATALOADER.ROBOVERSE.cfg_opts)")  # fmt: skip
    cameras, frame = _cameras(rv)
    num_cam = _check(q["num_cam"], "int", key + "num_cam")
    if num_cam != len(cameras):
        raise _unsupported(key + "num_cam", num_cam, f"IMAGE.cam_list gives {len(cameras)} camera(s) {cameras}")
    crop = float(_check(rv["IMAGE.crop_img"], "number", "IMAGE.crop_img"))
    resize = _check(rv["IMAGE.img_size"], "int", "IMAGE.img_size")
    if resize not in (0, size):
        raise _unsupported("roboverse IMAGE.img_size", resize, f"MODEL.QWEN.rgb_img_size is {size}")
    if frame and int(frame[0] * crop) != round(frame[0] * crop):  # the authors truncate, vla0 rounds
        raise _unsupported(
            "roboverse IMAGE.crop_img", crop, f"its crop of a {frame[0]}-pixel frame is not a whole number"
        )
    jitter = {k: float(_check(rv[f"IMAGE.{k}_aug"], "number", f"IMAGE.{k}_aug"))
              for k in ("brightness", "contrast", "saturation", "hue")}  # fmt: skip
    images = ImageConfig(cameras=cameras, size=size, crop_scale=crop, tile=_check(q["tiled_rgb_imgs"], "bool",
                         key + "tiled_rgb_imgs"), jitter=any(jitter.values()), camera_shape=frame, **jitter)  # fmt: skip
    masking = MaskingConfig(
        enabled=True,
        p_unmasked=AUTHORS_P_UNMASKED,
        max_fraction=float(_check(q["action_mask_aug_per"], "number", key + "action_mask_aug_per")),
    )
    if horizon < 1 or bins < 1:
        raise _unsupported(key + ("horizon" if horizon < 1 else "num_bins_actions"), min(horizon, bins), "must be >= 1")
    try:
        action = ActionConfig(horizon=horizon, bins=bins, low=low, high=high)
    except UserError as e:  # statistics the codec cannot use (max <= min)
        raise UserError(f"{STATS_FILE}: {e}") from None
    return PolicyConfig(
        model=_check(q["qwen_model_id"], "str", key + "qwen_model_id"),
        action=action,
        images=images,
        prompt=PromptConfig(add_vision_id=_check(q["add_vision_id"], "bool", key + "add_vision_id")),
        masking=masking,
        ensemble=EnsembleConfig(**vars(PAPER_ENSEMBLE)),
    )


# -- finding the release -------------------------------------------------------------------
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
    from vla0.model import _check_folder_files

    if (model / "adapter_config.json").is_file():
        raise UserError(f"{model} holds LoRA adapters (adapter_config.json), not the full weights: merge them first")
    _check_folder_files(model)  # config.json, readable weights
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

    from vla0.encoder import SampleEncoder

    try:
        processor = AutoProcessor.from_pretrained(str(folder))
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise UserError(f"the processor in {MODEL_DIR}/ cannot be loaded: {one_line(e)}") from None
    try:
        SampleEncoder(processor, config)
    except UserError as e:  # it names the temporary folder the import is written into
        raise UserError(str(e).replace(str(folder), str(shown))) from None


def import_release(src: str, out: str | Path, copy: bool = False, cache_dir: str | Path | None = None,
                   link: bool = False) -> ImportResult:  # fmt: skip
    """Convert the release at ``src`` (folder or hub id) into the vla0 checkpoint ``out``, atomically.

    The weights are copied (reflinked where the file system can: ``vla0.filecopy``), so a later save
    into ``out`` cannot change the release or the hub cache. ``link`` hard-links them instead and makes
    them read-only, the release's names too. ``copy=True`` asks for the default (old callers pass it)."""
    if copy and link:
        raise UserError("--copy and --link contradict each other: give one (copying is the default)")
    release = find_release(resolve_source(src, cache_dir))
    out = Path(out).expanduser()
    if out.resolve().is_relative_to(release.model.resolve()):  # its files would join the weights they link to
        raise UserError(f"--out {out} is inside the release's {MODEL_DIR}/ ({release.model}): choose a folder "
                        "outside it")  # fmt: skip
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
        (tmp / PROVENANCE_FILE).write_text(json.dumps({"source": src, "release": str(release.folder), "digest": digest,
                                                       "stats": {"min": low, "max": high}}, indent=2))  # fmt: skip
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
        result.notes.append(f"{MODEL_DIR}/generation_config.json sets repetition_penalty {penalty}: the authors' "
                            "transformers generate applied it to their greedy decoding")  # fmt: skip
    frame = config.images.camera_shape
    if frame and round(frame[0] * config.images.crop_scale) != config.images.size:
        result.notes.append("the crop is resized to the model's image size with antialiasing (the authors' "
                            "bilinear resize has none): pixels differ slightly")  # fmt: skip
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
    return (f"{head}: H {c.action.horizon}, D {c.action.action_dim}, B {c.action.bins}, cameras {cams} at "
            f"{c.images.size}px, crop {c.images.crop_scale}, 'Picture N:' labels {label}, ensembling "
            f"{c.ensemble.mode} every {c.ensemble.execute_steps} step(s) over {c.ensemble.max_chunks} chunks{files}")  # fmt: skip
