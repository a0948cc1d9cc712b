"""The 0.1 names, importable, with their warning, until vla0 0.3 (``REMOVED_IN``).

They are the modules of vla0 0.1's flat layout (``vla0.codec``: ``vla0.recipe.codec``), the old
modules that are packages (``from vla0.model import VLA0Model``: ``vla0.model.vlm``) and three
names whose modules belong to another floor of the layers (``vla0.policy.ensemble``:
``vla0.recipe.ensemble``; docs/extending.md). Each gives the new module's objects, with a
``DeprecationWarning`` naming the new module and the release the old name goes in.
``from vla0.policy import Policy`` and ``from vla0.client import PolicyClient`` are the public
names and warn about nothing. Nothing here is imported until an old name is asked for.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings

REMOVED_IN = "0.3"  # the release without the old names

MOVED = {  # old module -> where its names are
    "vla0.ablate": "vla0.experiments.ablate",
    "vla0.authors": "vla0.importers.authors",
    "vla0.chat": "vla0.recipe.chat",
    "vla0.cliconfig": "vla0.cli.flags",
    "vla0.codec": "vla0.recipe.codec",
    "vla0.commands": "vla0.cli",
    "vla0.dataset": "vla0.train.dataset",
    "vla0.decode": "vla0.model.decode",
    "vla0.decode_device": "vla0.model.decode_device",
    "vla0.devices": "vla0.model.devices",
    "vla0.encoder": "vla0.model.encoder",
    "vla0.ensemble": "vla0.recipe.ensemble",
    "vla0.filecopy": "vla0.storage.filecopy",
    "vla0.fsdp": "vla0.train.fsdp",
    "vla0.images": "vla0.recipe.images",
    "vla0.lock": "vla0.storage.lock",
    "vla0.masking": "vla0.recipe.masking",
    "vla0.observations": "vla0.policy.observations",
    "vla0.pinning": "vla0.model.families",
    "vla0.policy_base": "vla0.policy.stream",
    "vla0.prompt": "vla0.recipe.prompt",
    "vla0.quickstart": "vla0.experiments.quickstart",
    "vla0.quiet": "vla0.cli.quiet",
    "vla0.records": "vla0.storage.records",
    "vla0.run_folder": "vla0.train.run_folder",
    "vla0.server": "vla0.serve.server",
    "vla0.shapes": "vla0.testing.shapes",
    "vla0.tiny": "vla0.testing.tiny",
    "vla0.tiny_qwen3_vl": "vla0.testing.tiny_qwen3_vl",
    "vla0.tiny_smolvlm": "vla0.testing.tiny_smolvlm",
    "vla0.wire": "vla0.serve.wire",
    # modules of other floors, to keep the folders in layers (docs/extending.md)
    "vla0.policy.ensemble": "vla0.recipe.ensemble",
    "vla0.policy.loading": "vla0.cli.loading",
    "vla0.recipe.encoder": "vla0.model.encoder",
} | {
    f"vla0.commands.{name}": f"vla0.cli.{name}"
    for name in (
        "ablate",
        "demos",
        "eval_libero",
        "evaluate",
        "export",
        "import_authors",
        "quickstart",
        "serve",
        "tiny",
        "train",
    )
}
# old modules whose name is a package now: their old names are found in these modules
PACKAGES = {"vla0.model": "vla0.model.vlm", "vla0.policy": "vla0.policy.local", "vla0.train": "vla0.train.loop"}
PUBLIC = {("vla0.policy", "Policy")}  # where users' scripts import it: no warning


def warn(old: str, new: str, stacklevel: int = 3) -> None:
    warnings.warn(
        f"{old} is now {new}; the old name goes in vla0 {REMOVED_IN}", DeprecationWarning, stacklevel=stacklevel
    )


class MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old names (last on ``sys.meta_path``: a real module always wins)."""

    def find_spec(self, name, path=None, target=None):
        if _new_name(name) is None:
            return None
        is_package = any(other.startswith(name + ".") for other in MOVED)
        return importlib.machinery.ModuleSpec(name, self, is_package=is_package)

    def create_module(self, spec):
        return None  # a plain module, filled in by exec_module

    def exec_module(self, module) -> None:
        new = _new_name(module.__name__)
        warn(module.__name__, new)
        real = importlib.import_module(new)
        module.__dict__.update({k: v for k, v in vars(real).items() if not k.startswith("__")})
        module.__doc__ = f"Moved: {new}. " + (real.__doc__ or "")


    def get_code(self, name):
        """``python -m OLD`` (runpy asks the loader for the module's code): run the new module as the main
        one, after one line on stderr naming it."""
        new = _new_name(name)
        run = new.removesuffix(".__main__")
        old = name.removesuffix(".__main__")
        note = f"python -m {old}: now python -m {run}; the old name goes in vla0 {REMOVED_IN}"
        source = (
            f"import runpy, sys\nprint({note!r}, file=sys.stderr)\n"
            f"runpy.run_module({run!r}, run_name='__main__', alter_sys=True)\n"
        )
        return compile(source, f"<{name}, moved to {new}>", "exec")


def _new_name(name: str) -> str | None:
    """Where the old module ``name`` is now (an old package's ``__main__``: the new package's); None: not moved."""
    if name in MOVED:
        return MOVED[name]
    package = name.removesuffix(".__main__")
    if package != name and package in MOVED:
        return f"{MOVED[package]}.__main__"
    return None


def install() -> None:
    if not any(isinstance(f, MovedModules) for f in sys.meta_path):
        sys.meta_path.append(MovedModules())


def package_attribute(package: str, name: str):
    """``vla0.model.VLA0Model`` and the like: a name of the module the package's name was."""
    if importlib.util.find_spec(f"{package}.{name}") is not None:  # a submodule not imported yet
        return importlib.import_module(f"{package}.{name}")
    module = importlib.import_module(PACKAGES[package])
    if name.startswith("__") or not hasattr(module, name):
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    if (package, name) not in PUBLIC:
        warn(f"{package}.{name}", f"{PACKAGES[package]}.{name}", stacklevel=4)  # the user's line
    value = getattr(module, name)
    setattr(sys.modules[package], name, value)  # found once: warned once
    return value
