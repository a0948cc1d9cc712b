"""The authors' training config (``config.yaml``, a yacs dump) -> a vla0 ``PolicyConfig``.

``read_config`` reads it with ``yaml.safe_load``; ``policy_config`` maps its keys (the table in
``vla0.importers.authors``) onto a ``PolicyConfig``, with the authors' defaults for the keys a dump lacks
and their LIBERO dataset config as facts. A value the import cannot honour is refused, naming
the key.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from vla0.config import BINS_RANGE, ActionConfig, MaskingConfig, PolicyConfig, PromptConfig
from vla0.errors import UserError, one_line
from vla0.recipe.ensemble import EnsembleConfig
from vla0.recipe.images import ImageConfig

# the release's parts (``vla0.importers.authors.find_release``)
MODEL_DIR, STATS_FILE, CONFIG_YAML = "model_last", "dataset_stats.pkl", "config.yaml"
# -- the authors' settings, as facts -------------------------------------------------------
# rv_train/configs.py defaults of the keys that shape the policy (a dump has them all)
QWEN_DEFAULTS = {
    "action_type": "original",
    "original_action_dim": 4,
    "horizon": 8,
    "history": 1,
    "qwen_model_id": "Qwen/Qwen2.5-VL-3B-Instruct",
    "use_lora": True,
    "num_cam": 1,
    "rgb_input": True,
    "rgb_img_size": [84, 84],
    "add_vision_id": False,
    "tiled_rgb_imgs": False,
    "num_bins_actions": 1000,
    "action_mask_aug_per": 0.1,
}
QWEN_IGNORED = {"use_qlora", "lora_config", "lora_rank", "use_flash_attention_2", "attention_dropout"}  # no effect
# roboverse/configs.py defaults, flattened
ROBOVERSE_DEFAULTS = {
    "unifier": "image",
    "datasets": ["lerobot"],
    "history": 5,
    "horizon": 5,
    "load_depth": False,
    "load_original_action": False,
    "IMAGE.cam_list": ["3p1"],
    "IMAGE.return_ee": False,
    "IMAGE.return_ori_act": False,
    "IMAGE.return_proprio": False,
    "IMAGE.crop_img": 1.0,
    "IMAGE.img_size": 0,
    "IMAGE.brightness_aug": 0.0,
    "IMAGE.contrast_aug": 0.0,
    "IMAGE.saturation_aug": 0.0,
    "IMAGE.hue_aug": 0.0,
    "LEROBOT.repo_id": "danaaubakirova/koch_test",
    "LEROBOT.le_cam_list": None,
    "LEROBOT.rv_cam_list": None,
    "LEROBOT.action_key": "action",
    "LEROBOT.state_key": "observation.state",
    "LEROBOT.convert_ori_act_to_delta_act": False,
    "LEROBOT.remove_noop_actions": False,
    "LEROBOT.fps": -1,
}
# the dataset configs of the authors' repository that a release may name, by file name
DATASET_CONFIGS = {
    "img_libero_aug.yaml": {
        "unifier": "image",
        "history": 1,
        "horizon": 8,
        "datasets": ["lerobot"],
        "LEROBOT.repo_id": "physical-intelligence/libero",
        "LEROBOT.action_key": "actions",
        "LEROBOT.state_key": "state",
        "IMAGE.crop_img": 1.0,
        "IMAGE.brightness_aug": 0.2,
        "IMAGE.contrast_aug": 0.2,
        "IMAGE.saturation_aug": 0.2,
        "IMAGE.hue_aug": 0.05,
        "IMAGE.return_ori_act": True,
    },
}
ROBOVERSE_CAMERAS = ["3p1", "3p2", "3p3", "wrist_left1", "wrist_right1"]  # LeRobot cameras are named these, in order
# LeRobot camera keys (meta/info.json order) and frame size of the datasets a release may be trained on
DATASET_CAMERAS = {"physical-intelligence/libero": (["image", "wrist_image"], [256, 256])}
PAPER_ENSEMBLE = EnsembleConfig(mode="v1", execute_steps=1, max_chunks=8)  # --action_horizon 1 --ensemble_prediction 8
AUTHORS_P_UNMASKED = 0.1  # their trainer leaves 10% of samples unmasked (not a config key)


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
        raise UserError(
            f"{path}{line}: {e.problem} (read with yaml.safe_load: Python tags are refused, nothing in the file runs)"
        ) from None
    except yaml.YAMLError as e:
        raise UserError(f"{path} is not valid YAML: {one_line(e)}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path} must hold a mapping (a yacs dump), got {type(data).__name__}")
    return data


def _check(value, kind: str, key: str):
    """A config value of the expected kind, or a UserError naming the key and the value."""
    ok = {
        "int": isinstance(value, int) and not isinstance(value, bool),
        "bool": isinstance(value, bool),
        "str": isinstance(value, str),
        "number": isinstance(value, (int, float)) and not isinstance(value, bool),
        "list": isinstance(value, (list, tuple)),
    }[kind]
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
        raise _unsupported(
            "DATALOADER.ROBOVERSE.cfg_path",
            cfg_path,
            "it names a file of the authors' repository "
            f"whose values vla0 does not know (known: {', '.join(DATASET_CONFIGS)})",
        )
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
        raise _unsupported(
            f"MODEL.QWEN.{unknown[0]}",
            given[unknown[0]],
            "an option this import does not know; it may change what the model sees",
        )
    q = {**QWEN_DEFAULTS, **given}
    key = "MODEL.QWEN."
    for name, want, why in (
        ("action_type", "original", "only the dataset's own actions are supported"),
        ("history", 1, "vla0 feeds the current frame only"),
        ("rgb_input", True, "a VLA-0 policy reads camera images"),
        ("use_lora", False, "model_last then holds LoRA adapters, not the full weights"),
    ):
        if q[name] != want:
            raise _unsupported(key + name, q[name], why)
    horizon = _check(q["horizon"], "int", key + "horizon")
    if horizon < 1:
        raise _unsupported(key + "horizon", horizon, "the action horizon H must be >= 1")
    bins = _check(q["num_bins_actions"], "int", key + "num_bins_actions")
    if not BINS_RANGE[0] <= bins <= BINS_RANGE[1]:
        raise _unsupported(
            key + "num_bins_actions",
            bins,
            f"the action bins B must be {BINS_RANGE[0]}..{BINS_RANGE[1]} "
            "(each action dimension is written as an integer 0..B; the authors' release uses 1000)",
        )
    dims = _check(q["original_action_dim"], "int", key + "original_action_dim")
    if dims != len(low):
        raise UserError(
            f"config.yaml: MODEL.QWEN.original_action_dim = {dims}, but {STATS_FILE} has statistics "
            f"for {len(low)} action dimensions"
        )
    size = _image_size(q["rgb_img_size"])
    rv = roboverse_settings(cfg)
    for name, want, why in (
        ("unifier", "image", "the authors' image unifier"),
        ("history", 1, "one frame only"),
        ("IMAGE.return_ee", False, "end-effector targets are not the dataset's actions"),
        ("LEROBOT.convert_ori_act_to_delta_act", False, "the model then writes actions relative to the last one"),
    ):
        if rv[name] != want:
            raise _unsupported(f"roboverse {name}", rv[name], why)
    if rv["horizon"] != horizon:
        raise _unsupported(
            "roboverse horizon",
            rv["horizon"],
            f"the dataset's horizon must equal MODEL.QWEN.horizon "
            f"{horizon} (set horizon:{horizon} in DATALOADER.ROBOVERSE.cfg_opts)",
        )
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
    jitter = {
        k: float(_check(rv[f"IMAGE.{k}_aug"], "number", f"IMAGE.{k}_aug"))
        for k in ("brightness", "contrast", "saturation", "hue")
    }
    images = ImageConfig(
        cameras=cameras,
        size=size,
        crop_scale=crop,
        tile=_check(q["tiled_rgb_imgs"], "bool", key + "tiled_rgb_imgs"),
        jitter=any(jitter.values()),
        camera_shape=frame,
        **jitter,
    )
    masking = MaskingConfig(
        enabled=True,
        p_unmasked=AUTHORS_P_UNMASKED,
        max_fraction=float(_check(q["action_mask_aug_per"], "number", key + "action_mask_aug_per")),
    )
    try:
        action = ActionConfig(horizon=horizon, bins=bins, low=low, high=high)
    except UserError as e:  # statistics the codec cannot use (max <= min); H and B are checked above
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
