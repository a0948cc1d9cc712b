"""The package's shape: no import cycles between files (imports inside functions included), no
private name taken from another module, and the command layer (``vla0.cli``) imported by no
library module. Read from the source with ``ast``; nothing is imported."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGES = [SRC / "vla0"]
MAX_LINES = 450  # files of a few hundred lines, one concept each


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


def test_no_import_cycles_between_files():
    _, edges, _ = _graph()
    assert _cycles(edges) == []


def test_no_private_name_is_imported_from_another_module():
    _, _, names = _graph()
    private = [f"{m}:{line} takes {name} from {t}" for m, t, name, line in names
               if name.startswith("_") and not name.startswith("__")]  # fmt: skip
    assert private == []


def test_library_modules_do_not_import_the_command_layer():
    _, edges, _ = _graph()
    wrong = [f"{m} imports {t}" for m, ts in edges.items() for t in ts
             if t.startswith("vla0.cli") and not m.startswith("vla0.cli")]  # fmt: skip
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
