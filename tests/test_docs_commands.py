"""Every command line in README.md and docs/ exists, with every flag it names.

The commands are taken out of the fenced code blocks and the inline code of the docs as they
are: ``vla0 ...``, ``.venv/bin/vla0 ...``, ``accelerate launch ... -m vla0.cli ...`` and
``torchrun ... -m vla0.cli ...`` (also inside a quoted ``bash -c '...'``), with ``\\`` line
continuations joined and ``#`` comments dropped. Each is walked through the real parser,
``vla0.cli.build_parser()``: every command word (``vla0 eval libero``, ``vla0 ablate
metaworld``; ``metaworld|libero`` names both) must be a command, every ``--flag`` one that
command accepts (the config flags ``cliconfig`` generates included), a value given to a flag
with choices one of them, and a bare word only where the command takes one. Placeholders
(``CKPT``, ``DIR``, ``<...>``, ``$VAR``, ``...``) stand for any value.

For ``lerobot-*`` lines (and ``python -m lerobot_policy_vla0.metaworld_steps``, which is
lerobot-eval) every ``--policy.NAME`` (other than LeRobot's ``type`` and ``path``) must be a
field of ``VLA0Config``. The test marked slow (it imports LeRobot's training and evaluation
configs, ~10 s) walks every other flag through the dataclasses LeRobot's parser reads
(``TrainPipelineConfig``, ``EvalPipelineConfig``, ``RolloutConfig``, ``RecordConfig``), with
the ``--X.type=`` choices resolved (the simulated arm of ``tests/lerobot_plugins`` included);
values are not checked there.

No model is loaded: the parser only.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import re
import shlex
import types
import typing
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SKIP_BLOCKS = {"python", "py", "json", "yaml", "toml", "text", "csv"}  # not shell: no command lines
SEPARATORS = {"|", "||", "&&", ";", "&", ">", ">>", "<", "2>", "2>&1", "&>", "2>/dev/null"}
LEROBOT_OWN_POLICY_FIELDS = {"type", "path"}
# an inline span is a command line when it starts as one (not `cannot reach a vla0 server at ...`)
INLINE_COMMAND = re.compile(r"(\S*bin/)?vla0 |accelerate |torchrun |python3? -m |lerobot-|[A-Z_]+=\S* ")


@dataclasses.dataclass
class Command:
    where: str  # file:line
    kind: str  # "vla0" or "lerobot"
    args: list[str]  # after `vla0` / `-m vla0.cli` (vla0) or the whole line (lerobot)
    inline: bool = False  # an inline span names a flag (`vla0 serve --max-batch`) without its value

    def __str__(self) -> str:
        return f"{self.where}: {' '.join(self.args)}"


def code_texts(text: str):
    """(line number, code, inline) of every shell line of a fenced block (continuations joined)
    and of every inline code span outside the blocks that starts as a command line does."""
    lines = text.splitlines()
    prose: list[tuple[int, str]] = []
    i = 0
    while i < len(lines):
        fence = re.match(r"^\s*```\s*([\w+-]*)", lines[i])
        if not fence:
            prose.append((i + 1, lines[i]))
            i += 1
            continue
        lang, i = fence.group(1).lower(), i + 1
        pending, start = "", None
        while i < len(lines) and not re.match(r"^\s*```", lines[i]):
            if lang not in SKIP_BLOCKS:
                line = lines[i]
                start = start or i + 1
                if line.rstrip().endswith("\\"):
                    pending += line.rstrip()[:-1] + " "
                else:
                    yield start, pending + line, False
                    pending, start = "", None
            i += 1
        if pending:
            yield start, pending, False
        i += 1  # the closing fence
    # inline spans may run over a line break within a paragraph
    paragraph: list[tuple[int, str]] = []
    for number, line in prose + [(0, "")]:
        if line.strip():
            paragraph.append((number, line))
            continue
        if paragraph:
            joined = "\n".join(ln for _, ln in paragraph)
            for m in re.finditer(r"(?<!`)`([^`]+)`(?!`)", joined):
                span = m.group(1).replace("\n", " ")
                if ": " in span or not INLINE_COMMAND.match(span):  # `vla0 serve: error: ...` is a message
                    continue
                yield paragraph[0][0] + joined.count("\n", 0, m.start()), span, True
        paragraph = []


def split(code: str) -> list[str]:
    try:
        return shlex.split(code, comments=True)
    except ValueError:  # unbalanced quotes in prose: words are enough
        return code.split("#")[0].split()


def commands_in(code: str, where: str, inline: bool = False) -> list[Command]:
    tokens = split(code)
    found: list[Command] = []
    for i, tok in enumerate(tokens):
        start = None
        if tok == "vla0" or tok.endswith("bin/vla0"):
            start = i + 1
        elif tok == "-m" and i + 1 < len(tokens) and tokens[i + 1] in ("vla0", "vla0.cli"):
            start = i + 2
        elif tok.startswith("lerobot-") or (
            tok == "-m" and tokens[i + 1 : i + 2] and tokens[i + 1].startswith("lerobot_policy_vla0")
        ):
            end = next((j for j in range(i + 1, len(tokens)) if tokens[j] in SEPARATORS), len(tokens))
            found.append(Command(where, "lerobot", tokens[i:end], inline))
        elif " " in tok and i > 0:  # a quoted command line, as in `bash -c '...'`
            found += commands_in(tok, where, inline)
        if start is not None:
            end = next((j for j in range(start, len(tokens)) if tokens[j] in SEPARATORS), len(tokens))
            found.append(Command(where, "vla0", [t.rstrip(";") for t in tokens[start:end]], inline))
    return found


def documented_commands() -> list[Command]:
    found = []
    for path in DOCS:
        for number, code, inline in code_texts(path.read_text()):
            found += commands_in(code, f"{path.relative_to(ROOT)}:{number}", inline)
    return found


def is_placeholder(value: str) -> bool:
    """CKPT, DIR, N, <name>, $VAR, "$(cat f)", ..., X|Y-alternatives with a placeholder."""
    return any(s in value for s in ("<", "$", "...", "…", "*")) or bool(re.fullmatch(r"[A-Z][A-Z0-9_/:.-]*", value))


@functools.cache
def parser() -> argparse.ArgumentParser:
    from vla0.cli import build_parser

    return build_parser()


def _subcommands(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser] | None:
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices
    return None


def problems_of(args: list[str], p: argparse.ArgumentParser | None = None, path: str = "vla0",
                inline: bool = False) -> list[str]:  # fmt: skip
    """What in ``args`` the parser ``p`` (default: ``vla0``'s) would not accept; ``inline``: a
    flag may stand without its value (prose names it)."""
    p = p or parser()
    options = {s: a for a in p._actions for s in a.option_strings}
    takes_words = any(not a.option_strings and not isinstance(a, argparse._SubParsersAction) for a in p._actions)
    subcommands = _subcommands(p)
    problems: list[str] = []
    i = 0
    while i < len(args):
        tok = args[i]
        i += 1
        if tok in ("...", "…") or (tok.startswith("[") and tok.endswith("]") and "-" not in tok):
            continue
        tok = tok.strip("[]") if tok.startswith("[") or tok.endswith("]") else tok
        if tok.startswith("-") and len(tok) > 1 and not re.fullmatch(r"-[\d.]+", tok):
            name, eq, value = tok.partition("=")
            action = options.get(name)
            if action is None:
                problems.append(f"`{path}` has no flag {name}")
                continue
            values = [value] if eq else []
            if not eq and action.nargs != 0:
                want = 1 if action.nargs in (None, "?") else len(args)
                while len(values) < want and i < len(args) and not args[i].startswith("-"):
                    values.append(args[i].strip("[]"))
                    i += 1
                if action.nargs is None and not values and not inline:
                    problems.append(f"`{path} {name}` needs a value")
            if action.choices is not None and subcommands is None:
                for v in values:
                    alternatives = v.split("|")
                    if any(is_placeholder(a) for a in alternatives):
                        continue
                    wrong = [a for a in alternatives if a not in {str(c) for c in action.choices}]
                    if wrong:
                        problems.append(f"`{path} {name}` takes one of {sorted(map(str, action.choices))}, not {wrong}")
            continue
        if subcommands is not None:
            if is_placeholder(tok):  # `vla0 <command>`
                return problems
            if tok.endswith(":"):  # `vla0 serve: error: ...` is output, not a command
                return problems
            for alt in tok.split("|"):
                if alt not in subcommands:
                    problems.append(f"`{path}` has no command {alt!r} (it has {', '.join(subcommands)})")
                else:
                    problems += problems_of(args[i:], subcommands[alt], f"{path} {alt}", inline)
            return problems
        if not takes_words and not is_placeholder(tok):
            problems.append(f"`{path}` takes no argument {tok!r}")
    return problems


@functools.cache
def vla0_lerobot_fields() -> frozenset[str]:
    from lerobot_policy_vla0.configuration_vla0 import VLA0Config

    return frozenset(f.name for f in dataclasses.fields(VLA0Config))


def lerobot_problems(args: list[str]) -> list[str]:
    problems = []
    for tok in args:
        m = re.match(r"--policy\.([\w-]+)", tok)
        if m and m.group(1) not in LEROBOT_OWN_POLICY_FIELDS and m.group(1) not in vla0_lerobot_fields():
            problems.append(f"`{args[0]}`: VLA0Config has no field {m.group(1)!r} (--policy.{m.group(1)})")
    return problems


# the dataclass each LeRobot command parses its flags into (draccus: --a.b=V sets field b of a)
LEROBOT_CONFIGS = {
    "lerobot-train": ("lerobot.configs.train", "TrainPipelineConfig"),
    "lerobot-eval": ("lerobot.configs.eval", "EvalPipelineConfig"),
    "lerobot-rollout": ("lerobot.scripts.lerobot_rollout", "RolloutConfig"),  # importing it registers the robots
    "lerobot-record": ("lerobot.scripts.lerobot_record", "RecordConfig"),
}


def _field_types(cls) -> dict:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # a forward reference draccus resolves itself
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _one_type(hint):
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        rest = [a for a in typing.get_args(hint) if a is not type(None)]
        return rest[0] if len(rest) == 1 else None
    return hint


def lerobot_flag_problems(args: list[str]) -> list[str]:
    """Flags of a lerobot-* line that its config has no field for (the policy is vla0's unless a
    ``--policy.type=`` says otherwise)."""
    import importlib

    tool = args[0] if args[0].startswith("lerobot-") else "lerobot-eval"  # -m lerobot_policy_vla0.metaworld_steps
    if tool not in LEROBOT_CONFIGS:
        return []
    module, name = LEROBOT_CONFIGS[tool]
    root = getattr(importlib.import_module(module), name)
    chosen = dict(m.groups() for a in args if (m := re.match(r"--([\w.]+)\.type=(\S+)", a)))
    chosen.setdefault("policy", "vla0")  # a --policy.path folder in these docs is a vla0 policy
    problems = []
    for arg in args[1:]:
        if not arg.startswith("--") or arg.startswith("--env.episode_length") and tool != args[0]:
            continue
        parts = arg[2:].partition("=")[0].split(".")
        cls, choice, prefix = root, None, []
        for part in parts:
            group = ".".join(prefix)
            if part == "type" and choice is not None:  # --X.type= names a registered class
                if chosen[group] not in choice.get_known_choices():
                    problems.append(f"`{tool}`: no {group} type {chosen[group]!r}")
                break
            if (prefix == ["policy"] and part == "path") or cls is None:
                break
            fields = _field_types(cls)
            if part not in fields:
                problems.append(f"`{tool}` has no flag --{'.'.join(parts)} ({cls.__name__} has no field {part!r})")
                break
            hint, prefix = _one_type(fields[part]), [*prefix, part]
            choice = hint if hint is not None and hasattr(hint, "get_known_choices") else None
            if choice is not None:  # a choice: --X.type= picks the class
                picked = chosen.get(".".join(prefix))
                if picked in hint.get_known_choices():
                    cls = hint.get_choice_class(picked)
                else:  # no type given: the base class's fields; an unknown one is named at its --X.type
                    cls = hint if picked is None else None
            elif hint is not None and dataclasses.is_dataclass(hint):
                cls = hint
            else:  # a value (a dict, a list, a number): nothing below it to check
                cls = None
    return problems


def test_every_documented_command_and_flag_exists():
    commands = documented_commands()
    vla0_lines = [c for c in commands if c.kind == "vla0"]
    # the collector sees the docs' commands (a regex that stopped matching would pass vacuously)
    assert len(vla0_lines) > 100, len(vla0_lines)
    assert len([c for c in commands if c.kind == "lerobot"]) > 5
    seen = {" ".join(c.args[:2]) for c in vla0_lines}
    assert {
        "train --preset",
        "eval metaworld",
        "eval libero",
        "eval merge",
        "ablate metaworld",
        "serve --policy",
    } <= seen
    failures = []
    for c in commands:
        found = problems_of(c.args, inline=c.inline) if c.kind == "vla0" else lerobot_problems(c.args)
        failures += [f"{c.where}: {p}    [{' '.join(c.args)}]" for p in found]
    assert not failures, "documented commands the parser would refuse:\n" + "\n".join(failures)


# The checker itself: rows that must fail, and rows that must pass, as the docs write them.
@pytest.mark.parametrize(
    "code, expected",
    [
        ("vla0 train --preset debug --no-such-flag 3", "has no flag --no-such-flag"),
        ("vla0 train --policy.images.no-such-field true", "has no flag --policy.images.no-such-field"),
        ("vla0 evaluate metaworld --policy CKPT", "has no command 'evaluate'"),
        ("vla0 eval metaworld|mujoco --policy CKPT", "has no command 'mujoco'"),
        ("vla0 eval metaworld --train.steps 5", "has no flag --train.steps"),
        ("vla0 train --preset paper", "takes one of"),
        ("vla0 serve runs/x --port 1", "takes no argument 'runs/x'"),
        ("accelerate launch --num_processes 8 -m vla0.cli train --preset libero --stpes 10", "has no flag --stpes"),
        (
            "torchrun --nproc-per-node 2 --no-python bash -c 'vla0 eval metaworld --policy P --shrad 1/2'",
            "has no flag --shrad",
        ),
        ("lerobot-train --policy.type=vla0 --policy.horizn=4", "no field 'horizn'"),
    ],
)
def test_the_checker_refuses_what_the_parser_refuses(code, expected):
    found = commands_in(code, "row")
    assert found, code
    problems = [p for c in found for p in (problems_of(c.args) if c.kind == "vla0" else lerobot_problems(c.args))]
    assert any(expected in p for p in problems), problems


@pytest.mark.parametrize(
    "code",
    [
        "vla0 train --preset libero --dataset lerobot/libero --out runs/libero --policy.images.tile true --train.steps 5",
        "vla0 train --preset libero ... --train.gradient-checkpointing true   # a comment --not-a-flag",
        "vla0 --debug train --out RUN --resume",
        "vla0 eval metaworld|libero --policy ws://HOST:PORT [--token T]",
        "vla0 eval metaworld --policy expert|zero|blind ...",
        "vla0 eval merge runs/mw-eval/shard_* --out runs/mw-eval/all",
        "vla0 ablate metaworld --out runs/ablations --variants full,no-masking --seeds 1",
        "vla0 <command>",
        ".venv/bin/vla0 quickstart --out quickstart",
        "accelerate launch --num_processes 8 -m vla0.cli train --preset libero --dataset lerobot/libero",
        "lerobot-train --policy.type=vla0 --policy.base_model=tiny --policy.horizon=4 --dataset.repo_id=x",
    ],
)
def test_the_checker_passes_what_the_parser_takes(code):
    found = commands_in(code, "row")
    assert found, code
    problems = [p for c in found for p in (problems_of(c.args) if c.kind == "vla0" else lerobot_problems(c.args))]
    assert not problems, problems


def test_the_collector_joins_continuations_and_reads_inline_spans_over_line_breaks():
    text = "Run\n\n```bash\nvla0 train --preset debug \\\n    --steps 5  # five\n```\n\nThe table: `vla0 ablate metaworld\n--out runs/a`.\n"
    codes = list(code_texts(text))
    assert (4, "vla0 train --preset debug      --steps 5  # five", False) in codes
    assert (8, "vla0 ablate metaworld --out runs/a", True) in codes
    assert [c.args for code in codes for c in commands_in(code[1], "x")] == [
        ["train", "--preset", "debug", "--steps", "5"], ["ablate", "metaworld", "--out", "runs/a"]]  # fmt: skip


@pytest.mark.slow
def test_every_documented_lerobot_flag_is_a_config_field(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "tests" / "lerobot_plugins"))  # the simulated SO-101 arm and leader
    import lerobot_policy_vla0  # noqa: F401  (registers --policy.type=vla0)
    import lerobot_robot_sim_so101  # noqa: F401
    import lerobot_teleoperator_sim_so101_leader  # noqa: F401

    lines = [c for c in documented_commands() if c.kind == "lerobot" and len(c.args) > 1]
    assert {c.args[0] for c in lines} >= {"lerobot-train", "lerobot-eval", "lerobot-rollout", "lerobot-record"}
    failures = [f"{c.where}: {p}" for c in lines for p in lerobot_flag_problems(c.args)]
    assert not failures, "documented LeRobot flags that LeRobot's config has no field for:\n" + "\n".join(failures)
    # the walk refuses what LeRobot's parser would: a flag and a nested field that do not exist, an unknown type
    assert lerobot_flag_problems(
        [
            "lerobot-train",
            "--policy.type=vla0",
            "--stepz=3",
            "--dataset.repoid=x",
            "--policy.horizn=3",
            "--policy.horizon=4",
            "--steps=3",
        ]
    ) == [  # fmt: skip
        "`lerobot-train` has no flag --stepz (TrainPipelineConfig has no field 'stepz')",
        "`lerobot-train` has no flag --dataset.repoid (DatasetConfig has no field 'repoid')",
        "`lerobot-train` has no flag --policy.horizn (VLA0Config has no field 'horizn')",
    ]
    assert lerobot_flag_problems(["lerobot-rollout", "--robot.type=so102_follower", "--robot.port=/dev/x"]) == [
        "`lerobot-rollout`: no robot type 'so102_follower'"
    ]
