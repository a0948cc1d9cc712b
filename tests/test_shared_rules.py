"""The rules that have one implementation each: a camera's key (``vla0.keys.camera_key``), an
atomic file write (``vla0.storage.records.write_atomic``), a choice among names
(``vla0.errors.check_choice``)."""

import os

import pytest

from vla0.errors import UserError, check_choice
from vla0.keys import camera_key
from vla0.storage.records import write_atomic


def test_a_camera_is_its_exact_key_or_its_last_dotted_part():
    assert camera_key("observation.images.wrist", {"observation.images.wrist": 1, "wrist": 2}) == "observation.images.wrist"
    assert camera_key("observation.images.wrist", {"wrist": 2, "image": 3}) == "wrist"
    assert camera_key("wrist", ("wrist", "image")) == "wrist"
    assert camera_key("observation.images.wrist", ("image",)) is None
    assert camera_key("wrist", ("observation.images.wrist",)) is None  # the rule goes one way


def test_the_sites_agree_on_the_rule():
    from vla0.integrations.vla_eval import camera_sources
    from vla0.recipe.images import find_camera
    from vla0.sim.libero import check_policy

    images = {"image": "agentview", "wrist_image": "wrist"}
    assert find_camera(images, "observation.images.wrist_image") == "wrist"
    assert camera_sources(["observation.images.image"], {"agentview": ("image",)}) == {"observation.images.image": "agentview"}
    check_policy(type("P", (), {"cameras": ["observation.images.image", "wrist_image"], "action_dim": 7})())
    with pytest.raises(UserError, match="reads cameras \\['observation.images.side'\\]"):
        check_policy(type("P", (), {"cameras": ["observation.images.side"], "action_dim": 7})())


def test_an_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "record.json"
    path.write_text("old")
    write_atomic(path, "new")
    assert path.read_text() == "new" and sorted(os.listdir(tmp_path)) == ["record.json"]

    def killed(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, "torn")
    assert path.read_text() == "new" and sorted(os.listdir(tmp_path)) == ["record.json"]


def test_a_choice_is_one_of_the_names_or_a_user_error():
    assert check_choice("--decode", "greedy", ("greedy", "speculative")) == "greedy"
    with pytest.raises(UserError, match="^--decode must be one of greedy, speculative; got 'beam'$"):
        check_choice("--decode", "beam", ("greedy", "speculative"))
