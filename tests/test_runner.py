"""The shared runner (vla0.sim.runner) and its log, on a fake simulator: folder identity,
strict log reading, the lock, decode counters and progress. No simulator runs here."""

import json
import struct

import numpy as np
import pytest

from vla0.errors import UserError
from vla0.policy.stream import ChunkPolicy
from vla0.recipe.ensemble import EnsembleConfig
from vla0.sim import runner
from vla0.sim.identity import IDENTITY_FILE, checkpoint_identity, claim_folder
from vla0.sim.results import EpisodeLog, EpisodeResult
from vla0.sim.runner import WorkItem, run_episodes
from vla0.storage.folders import identity_difference
from vla0.storage.lock import FolderLock


class FakeEnv:
    def __init__(self, item):
        self.item, self.closed = item, False

    def close(self):
        self.closed = True


class FakeSim:
    """Episodes of task 'win' succeed at step 3; every other task runs to its step limit."""

    fps = 10

    def __init__(self):
        self.envs = []

    def make_env(self, item):
        self.envs.append(FakeEnv(item))
        return self.envs[-1]

    def play(self, env, policy, item, on_step, frames):
        policy.reset()
        for step in range(1, item.max_steps + 1):
            action = policy.act({"step": step})
            if frames is not None:
                frames.append(np.full((16, 16, 3), 10 * step, np.uint8))
            on_step()
            if item.task == "win" and step == 3:
                return True, step, {"last": float(action[0])}
        return False, item.max_steps, {"last": float(action[0])}

    def video_name(self, item, success):
        return f"{item.task}_{item.episode}.mp4"


class Counting(ChunkPolicy):
    """A fixed action; keeps a vla0 Policy's counters: every call is counted, every 2nd
    is 'repaired' and every 3rd 'failed' (known exactly, unlike a random model's)."""

    action_dim, horizon, cameras = 2, 2, ()

    def __init__(self):
        super().__init__(EnsembleConfig(mode="none", execute_steps=2))
        self.calls = self.repaired_calls = self.failed_calls = 0

    def predict_chunk(self, obs):
        self.calls += 1
        self.repaired_calls += self.calls % 2 == 0
        self.failed_calls += self.calls % 3 == 0
        return np.full((2, 2), 0.5)


def items(tasks=("win", "lose"), episodes=2, max_steps=5):
    return [WorkItem("fake", t, e, 100 + e, max_steps, (t, e)) for t in tasks for e in range(episodes)]


def run(out, policy=None, identity=None, **kw):
    return run_episodes(FakeSim(), policy or Counting(), items(**kw), out, identity or {"policy": "counting"},
                        what="vla0 eval fake", progress=False)


# ---------------------------------------------------------------- the loop and its counters


def test_counters_outcomes_and_decode_rates_are_exact(tmp_path, capsys):
    policy = Counting()
    results = run(tmp_path, policy)
    by_key = {r.key: r for r in results}
    assert {k: (r.success, r.steps) for k, r in by_key.items()} == {
        ("fake", "win", 0): (True, 3), ("fake", "win", 1): (True, 3),
        ("fake", "lose", 0): (False, 5), ("fake", "lose", 1): (False, 5)}  # fmt: skip
    # 2 actions per call: 3 steps -> 2 calls, 5 steps -> 3 calls; 10 calls in all
    assert [by_key[("fake", t, e)].extra["calls"] for t in ("win", "lose") for e in (0, 1)] == [2, 2, 3, 3]
    assert policy.calls == 10 and policy.repaired_calls == 5 and policy.failed_calls == 3
    assert sum(r.extra["repaired_calls"] for r in results) == 5
    assert sum(r.extra["failed_calls"] for r in results) == 3
    assert all(r.extra["last"] == 0.5 for r in results)
    rates = runner.decode_rates(results)
    assert rates == {"calls": 10, "repaired_calls": 5, "failed_calls": 3, "repair_rate": 0.5, "failure_rate": 0.3}
    out = capsys.readouterr().out
    assert "4 episodes, 0 already done" in out
    assert "model outputs: 10 calls, 50.0% repaired, 30.0% failed to decode" in out
    assert "warning: 3 of 10 model outputs failed to decode" in out


def test_scripted_policies_print_no_decode_rates(tmp_path, capsys):
    from vla0.policy.stream import ZeroPolicy

    run(tmp_path, ZeroPolicy(2))
    assert runner.decode_rates(EpisodeLog(tmp_path).read()) is None
    assert "model outputs" not in capsys.readouterr().out


def test_one_env_per_env_key_and_per_task_policies(tmp_path):
    sim, made = FakeSim(), []

    def factory(task):
        made.append(task)
        return Counting()

    shared = [WorkItem("fake", t, e, e, 4, t) for t in ("win", "lose") for e in range(3)]
    run_episodes(sim, factory, shared, tmp_path, {"policy": "factory"}, what="vla0 eval fake", progress=False)
    assert [e.item.task for e in sim.envs] == ["win", "lose"] and all(e.closed for e in sim.envs)
    assert made == ["win", "lose"]


def test_progress_bar_counts_steps_and_shows_episodes_and_success(tmp_path, capsys):
    run_episodes(FakeSim(), Counting(), items(), tmp_path, {"policy": "p"}, what="vla0 eval fake", progress=True)
    err = capsys.readouterr().err
    assert "16/16" in err  # 2 x 3 + 2 x 5 steps: the total shrinks by the steps a success saves
    assert "episodes 4/4, success 2/4" in err and "step/s" in err


def test_videos_go_to_the_video_dir_and_decode(tmp_path):
    import av

    run_episodes(FakeSim(), Counting(), items(tasks=("win",), episodes=1), tmp_path / "log", {"policy": "p"},
                 what="vla0 eval fake", video=True, video_dir=tmp_path / "videos", progress=False)  # fmt: skip
    (result,) = EpisodeLog(tmp_path / "log").read()
    assert result.extra["video"] == "../videos/win_0.mp4"
    with av.open(str(tmp_path / "videos" / "win_0.mp4")) as c:
        assert len([f for f in c.decode(video=0)]) == 3


def test_video_episodes_records_the_first_n_of_each_task_only(tmp_path):
    """The quickstart records its videos while it evaluates: of episode 0 of each task, not of all."""
    run_episodes(FakeSim(), Counting(), items(episodes=3), tmp_path / "log", {"policy": "p"}, what="vla0 eval fake",
                 video=True, video_dir=tmp_path / "videos", progress=False, video_episodes=1)  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["lose_0.mp4", "win_0.mp4"]
    with_video = sorted((r.task, r.episode) for r in EpisodeLog(tmp_path / "log").read() if "video" in r.extra)
    assert with_video == [("lose", 0), ("win", 0)]


# ---------------------------------------------------------------- what produced a folder


def test_a_folder_made_by_another_policy_or_setting_is_refused(tmp_path):
    run(tmp_path, identity={"policy": "expert", "max_steps": 5})
    run(tmp_path, identity={"policy": "expert", "max_steps": 5})  # the same: resumes (nothing left)
    with pytest.raises(UserError, match=r"policy was 'expert', now 'zero'; use another --out"):
        run(tmp_path, identity={"policy": "zero", "max_steps": 5})
    with pytest.raises(UserError, match=r"max_steps was 5, now 6"):
        run(tmp_path, identity={"policy": "expert", "max_steps": 6})
    with pytest.raises(UserError, match=r"seed_every_episode was None, now True"):
        run(tmp_path, identity={"policy": "expert", "max_steps": 5, "seed_every_episode": True})
    assert len(EpisodeLog(tmp_path).read()) == 4  # nothing was added by the refused runs


def test_a_run_that_ended_before_its_first_episode_claims_nothing(tmp_path):
    class Broken(FakeSim):
        def make_env(self, item):
            raise RuntimeError("no display")

    with pytest.raises(RuntimeError):
        run_episodes(Broken(), Counting(), items(), tmp_path, {"policy": "a"}, what="vla0 eval fake", progress=False)
    run(tmp_path, identity={"policy": "b"})  # nothing was logged under "a": the folder is free
    assert json.loads((tmp_path / "run.json").read_text()) == {"policy": "b"}


@pytest.mark.parametrize("where", ["afile", "afile/out"])
def test_an_output_folder_that_is_a_file_is_one_line(tmp_path, where):
    """FolderLock makes the folder: a file in its place was a FileExistsError traceback from mkdir."""
    (tmp_path / "afile").write_text("x")
    out = tmp_path / where
    said = "is a file" if where == "afile" else f"is below {tmp_path / 'afile'}, which is a file"
    with pytest.raises(UserError, match=f"^{out} {said}, not a folder: choose another folder$"):
        run(out)
    from vla0.experiments.ablate import MetaWorldAblation, ablate_metaworld

    with pytest.raises(UserError, match=f"^{out} {said}, not a folder"):
        ablate_metaworld(MetaWorldAblation(out=str(out)))
    with pytest.raises(UserError, match=f"^{out} {said}, not a folder: give another --out$"):
        _claim_quickstart(out)  # no lock: the claim itself checks
    assert (tmp_path / "afile").read_text() == "x"


def test_episodes_without_an_identity_are_refused(tmp_path):
    EpisodeLog(tmp_path).append(EpisodeResult("fake", "win", 0, 100, True, 3))
    with pytest.raises(UserError, match="no run.json"):
        run(tmp_path)


def test_a_finished_episode_with_another_seed_is_refused(tmp_path):
    run(tmp_path, episodes=1)
    with pytest.raises(UserError, match="win episode 0 with seed 100, not 7"):
        run_episodes(FakeSim(), Counting(), [WorkItem("fake", "win", 0, 7, 5, 0)], tmp_path,
                     {"policy": "counting"}, what="vla0 eval fake", progress=False)  # fmt: skip


def test_identity_difference_names_the_first_field():
    assert identity_difference({"a": 1, "b": [1]}, {"a": 1, "b": [1]}) is None
    assert identity_difference({"a": 1, "b": 2}, {"a": 3, "b": 4}) == "a was 1, now 3 (and b)"
    assert identity_difference({"a": 1, "old": 1}, {"a": 1}) == "old was 1, now None"


def _fake_checkpoint(folder, weights=b"\x00" * 300_000):
    folder.mkdir()
    (folder / "vla0_config.json").write_text(json.dumps({"action": {"horizon": 4}}))
    header = json.dumps({"w": {"dtype": "U8", "shape": [len(weights)], "data_offsets": [0, len(weights)]}}).encode()
    (folder / "model.safetensors").write_bytes(struct.pack("<Q", len(header)) + header + weights)
    return folder


def test_checkpoint_identity_sees_config_and_weights(tmp_path):
    a = checkpoint_identity(_fake_checkpoint(tmp_path / "a"))
    b = checkpoint_identity(_fake_checkpoint(tmp_path / "b"))
    assert a["policy"] == str((tmp_path / "a").resolve()) and a["policy_digest"] == b["policy_digest"]
    trained = bytearray(300_000)
    trained[-5] = 1  # one byte near the end of the weights: another training step
    c = checkpoint_identity(_fake_checkpoint(tmp_path / "c", bytes(trained)))
    assert c["policy_digest"] != a["policy_digest"]
    (tmp_path / "b" / "vla0_config.json").write_text(json.dumps({"action": {"horizon": 8}}))
    assert checkpoint_identity(tmp_path / "b")["policy_digest"] != a["policy_digest"]
    assert checkpoint_identity("Qwen/Qwen2.5-VL-3B-Instruct") == {"policy": "Qwen/Qwen2.5-VL-3B-Instruct"}


# ---------------------------------------------------------------- one writer


def test_a_second_writer_is_refused_naming_the_holder(tmp_path):
    with FolderLock(tmp_path, "vla0 eval metaworld"):
        with pytest.raises(UserError, match=r"in use by vla0 eval metaworld \(pid \d+"):
            run(tmp_path)
    assert not EpisodeLog(tmp_path).path.exists()
    run(tmp_path)  # released: the folder is free again
    assert len(EpisodeLog(tmp_path).read()) == 4


# ---------------------------------------------------------------- the log


def _line(episode, **changes):
    return json.dumps({**{"suite": "s", "task": "t", "episode": episode, "seed": 0, "success": True, "steps": 3,
                          "extra": {}}, **changes})  # fmt: skip


def test_a_bad_middle_line_is_an_error_naming_file_and_line(tmp_path):
    log = EpisodeLog(tmp_path)
    log.path.write_text(_line(0) + "\n" + _line(1)[:20] + "\n" + _line(2) + "\n")
    with pytest.raises(UserError, match=r"episodes.jsonl line 2 is not JSON"):
        log.read()
    renamed = json.loads(_line(1))
    renamed["succeeded"] = renamed.pop("success")  # a renamed field must not silently re-run the episode
    log.path.write_text(_line(0) + "\n" + json.dumps(renamed) + "\n")
    with pytest.raises(UserError, match=r"line 2 is not an episode record .*succeeded"):
        log.read()
    log.path.write_text(_line(0) + "\n\n" + _line(2) + "\n")
    with pytest.raises(UserError, match="line 2"):
        log.read()
    log.path.write_text(_line(0) + "\n" + json.dumps(renamed) + "\n")  # even as the last line, with its newline
    with pytest.raises(UserError, match="line 2"):
        log.read()


def test_a_torn_last_line_is_tolerated_and_dropped_by_the_next_append(tmp_path):
    log = EpisodeLog(tmp_path)
    log.path.write_text(_line(0) + "\n" + _line(1) + "\n" + _line(2)[:25])
    assert sorted(r.episode for r in log.read()) == [0, 1]
    log.append(EpisodeResult("s", "t", 2, 0, False, 4))
    assert sorted(r.episode for r in log.read()) == [0, 1, 2]
    assert len(log.path.read_text().splitlines()) == 3  # the torn text is gone, not a middle line now
    log.path.write_text(log.path.read_text() + _line(3))  # complete, only the newline missing: kept
    assert sorted(r.episode for r in log.read()) == [0, 1, 2, 3]
    log.append(EpisodeResult("s", "t", 4, 0, False, 4))
    assert sorted(r.episode for r in log.read()) == [0, 1, 2, 3, 4]
    log.path.write_text(log.path.read_text() + _line(0, success=False) + "\n")  # a rerun replaces
    assert {r.episode: r.success for r in log.read()}[0] is False and len(log.read()) == 5


def _claim_ablation(out):
    from vla0.experiments.ablate import claim

    claim(out, {"benchmark": "metaworld"})


def _claim_quickstart(out):
    from vla0.experiments.quickstart import QuickstartConfig, claim_folder

    claim_folder(QuickstartConfig(out=str(out)), out)


@pytest.mark.parametrize("claim, name", [(lambda out: claim_folder(out, {"policy": "zero"}), IDENTITY_FILE),
                                         (_claim_ablation, "ablate.json"),
                                         (_claim_quickstart, "quickstart_config.json")])  # fmt: skip
@pytest.mark.parametrize("broken", ["{", "[1, 2]", "\xff"])
def test_every_folder_record_that_is_broken_is_one_line(tmp_path, claim, name, broken):
    """The three folder claims share vla0.storage.records: a torn or hand-edited record is one line naming it."""
    out = tmp_path / "out"
    EpisodeLog(out).append(EpisodeResult("metaworld", "reach-v3", 0, 10_000, True, 5))  # the runner reads it then
    (out / name).write_bytes(broken.encode("latin-1"))
    with pytest.raises(UserError, match=f"{out / name} (is not readable JSON|must hold a JSON object)"):
        claim(out)
