"""The package's shape: its folders in layers (``LAYERS``: a module imports its own layer and the
ones below, never one above, so no two folders import each other in a loop), no import cycles
between files (imports inside functions included), no private name taken from another module, and
the command layer (``vla0.cli``) imported by no library module. Read from the source with ``ast``;
nothing is imported. docs/extending.md says why each folder sits where it does."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGES = [SRC / "vla0"]
MAX_LINES = 450  # files of a few hundred lines, one concept each

# The floors, low to high, each a folder of vla0 or a top-level module (``vla0`` is the package's
# own ``__init__``). A module may import its own floor and those below: the ground (no vla0 imports
# but these), the output folders, the recipe as pure code (ensembling included), the checkpoint's
# config built from the recipe's parts, the VLM (and the sample encoder that feeds it), a checkpoint
# as a policy (beside the tiny test models), what runs a policy (serving, simulators, training),
# what is built from those, and the command line on top.
LAYERS = (
    ("vla0", "moved", "errors", "keys"),
    ("storage",),
    ("recipe",),
    ("config",),
    ("model",),
    ("policy", "testing"),
    ("serve", "client", "sim", "train"),
    ("importers", "integrations", "experiments"),
    ("cli",),
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for root in PACKAGES for p in sorted(root.rglob("*.py"))}


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The file a dotted name is read from: the longest prefix that is a module of ours."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def _imports(module: str, path: Path, modules: dict[str, Path]):
    """(imported module, names taken from it, line) for every import in the file, at any depth."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _resolve(alias.name, modules)
                if target:
                    yield target, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:  # "from vla0.policy import stream": the submodule
                    yield sub, [], node.lineno
                else:
                    target = _resolve(base, modules)
                    if target:
                        yield target, [alias.name], node.lineno


def _graph():
    modules = _modules()
    edges: dict[str, set[str]] = {m: set() for m in modules}
    names: list[tuple[str, str, str, int]] = []
    for module, path in modules.items():
        for target, taken, line in _imports(module, path, modules):
            if target != module:
                edges[module].add(target)
            names += [(module, target, name, line) for name in taken]
    return modules, edges, names


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def _unit(module: str) -> str:
    """The folder (or top-level module) of vla0 a module is in: ``vla0.recipe.codec`` -> ``recipe``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _floors(layers=LAYERS) -> dict[str, int]:
    return {unit: n for n, units in enumerate(layers) for unit in units}


def _upward(edges: dict[str, set[str]], layers=LAYERS) -> list[str]:
    """Every import of a module on a higher floor than the importer's, as a line naming both."""
    floor = _floors(layers)
    return [
        f"{m} (floor {floor[_unit(m)]}, {_unit(m)}) imports {t} (floor {floor[_unit(t)]}, {_unit(t)})"
        for m in sorted(edges)
        for t in sorted(edges[m])
        if floor[_unit(t)] > floor[_unit(m)]
    ]


def _folder_edges(edges: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for m, ts in edges.items():
        out.setdefault(_unit(m), set()).update(_unit(t) for t in ts if _unit(t) != _unit(m))
    for ts in list(out.values()):
        for t in ts:
            out.setdefault(t, set())
    return out


def test_every_folder_is_on_a_floor():
    assert sorted({_unit(m) for m in _modules()} - set(_floors())) == []


def test_no_module_imports_a_floor_above_its_own():
    _, edges, _ = _graph()
    assert _upward(edges) == []


def test_no_two_folders_import_each_other_in_a_loop():
    _, edges, _ = _graph()
    assert _cycles(_folder_edges(edges)) == []


def test_no_import_cycles_between_files():
    _, edges, _ = _graph()
    assert _cycles(edges) == []


def test_no_private_name_is_imported_from_another_module():
    _, _, names = _graph()
    private = [
        f"{m}:{line} takes {name} from {t}"
        for m, t, name, line in names
        if name.startswith("_") and not name.startswith("__")
    ]
    assert private == []


def test_library_modules_do_not_import_the_command_layer():
    _, edges, _ = _graph()
    wrong = [
        f"{m} imports {t}"
        for m, ts in edges.items()
        for t in ts
        if t.startswith("vla0.cli") and not m.startswith("vla0.cli")
    ]
    assert wrong == []


@pytest.mark.parametrize("module", sorted(_modules()))
def test_files_stay_a_few_hundred_lines(module):
    lines = len(_modules()[module].read_text().splitlines())
    assert lines <= MAX_LINES, f"{module} has {lines} lines"


def test_the_checker_sees_a_cycle_and_a_private_import(tmp_path, monkeypatch):
    pkg = tmp_path / "vla0"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from vla0.b import _hidden\n")
    (pkg / "b.py").write_text("def f():\n    import vla0.a\n_hidden = 1\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGES", [pkg])
    modules, edges, names = _graph()
    assert _cycles(edges) == [["vla0.a", "vla0.b"]]
    assert [(m, t, n) for m, t, n, _ in names] == [("vla0.a", "vla0.b", "_hidden")]


# The imports that closed vla0 0.1's loop through recipe, config, model, policy, serve and sim.
LOOP_OF_0_1 = {
    "vla0.recipe.encoder": {"vla0.model.families", "vla0.config"},
    "vla0.config": {"vla0.policy.ensemble", "vla0.recipe.codec"},
    "vla0.model.vlm": {"vla0.config", "vla0.recipe.encoder"},
    "vla0.policy.local": {"vla0.serve.wire", "vla0.model.vlm"},
    "vla0.policy.loading": {"vla0.serve.client", "vla0.sim.identity"},
    "vla0.sim.vectorised": {"vla0.policy.stream"},
    "vla0.serve.client": {"vla0.policy.observations"},
    "vla0.policy.ensemble": set(),
    "vla0.policy.stream": set(),
    "vla0.policy.observations": set(),
    "vla0.recipe.codec": set(),
    "vla0.model.families": set(),
    "vla0.serve.wire": set(),
    "vla0.sim.identity": set(),
}


def test_the_checker_reports_every_upward_import_of_the_old_loop():
    assert _upward(LOOP_OF_0_1) == [
        "vla0.config (floor 3, config) imports vla0.policy.ensemble (floor 5, policy)",
        "vla0.policy.loading (floor 5, policy) imports vla0.serve.client (floor 6, serve)",
        "vla0.policy.loading (floor 5, policy) imports vla0.sim.identity (floor 6, sim)",
        "vla0.policy.local (floor 5, policy) imports vla0.serve.wire (floor 6, serve)",
        "vla0.recipe.encoder (floor 2, recipe) imports vla0.config (floor 3, config)",
        "vla0.recipe.encoder (floor 2, recipe) imports vla0.model.families (floor 4, model)",
    ]
    assert _cycles(_folder_edges(LOOP_OF_0_1)) == [["config", "model", "policy", "recipe", "serve", "sim"]]


def test_the_checker_sees_an_upward_import_inside_a_function(tmp_path, monkeypatch):
    pkg = tmp_path / "vla0"
    for folder in ("recipe", "model"):
        (pkg / folder).mkdir(parents=True)
        (pkg / folder / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "recipe" / "enc.py").write_text("import numpy\n\n\ndef encode():\n    from vla0.model import fam\n")
    (pkg / "model" / "fam.py").write_text("from vla0.recipe.enc import encode\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGES", [pkg])
    _, edges, _ = _graph()
    assert _upward(edges) == ["vla0.recipe.enc (floor 2, recipe) imports vla0.model.fam (floor 4, model)"]
    assert _cycles(_folder_edges(edges)) == [["model", "recipe"]]
