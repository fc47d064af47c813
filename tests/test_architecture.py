"""The structure README.md's architecture section promises, checked on the source (``ast``):
which package may import which, no topic spelled outside the catalogue, no stage loading a
model, and modules small enough to read in one sitting."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from pipeline import catalogue
from pipeline.runner import codeversion

ROOT = Path(__file__).resolve().parent.parent
MAX_LINES = 500

# Package (prefix of a module name) -> project modules it must not import (prefixes).
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "schemas": ("pipeline", "stages"),
    "pipeline.kernels": ("pipeline.recording", "pipeline.store.mcap_io", "pipeline.runner.run", "pipeline.runner.stage",
                         "pipeline.runner.resources", "pipeline.models.data", "pipeline.sources", "pipeline.live",
                         "pipeline.views", "pipeline.cli", "stages"),
    "stages": ("pipeline.recording", "pipeline.store.mcap_io", "pipeline.runner.run", "pipeline.runner.resources", "pipeline.models.data",
               "pipeline.sources", "pipeline.live", "pipeline.views", "pipeline.cli"),
    "pipeline.live": ("pipeline.cli", "stages"),
    "pipeline.views": ("pipeline.cli", "pipeline.live", "stages"),
    "pipeline.reports.study": ("pipeline.cli", "pipeline.live"),
    "pipeline.recording": ("pipeline.runner.run", "pipeline.kernels", "pipeline.live", "pipeline.views", "pipeline.cli",
                           "stages"),
    "pipeline.store.mcap_io": ("pipeline.recording", "pipeline.runner.run", "pipeline.kernels", "pipeline.live",
                         "pipeline.views", "pipeline.cli", "stages"),
    "pipeline.catalogue": ("pipeline.recording", "pipeline.runner.run", "pipeline.kernels", "pipeline.live",
                           "pipeline.views", "pipeline.cli", "stages"),
    "pipeline.runner.run": ("pipeline.kernels", "pipeline.live", "pipeline.views", "pipeline.cli", "stages"),
}
# The one sanctioned crossing: live mode's comparison runs the offline stages on a live recording.
ALLOWED = {("pipeline.live.compare", "stages")}
MODEL_LOADERS = {"load", "load_private", "load_for_rmr", "load_for_strain", "load_rotator_cuff_sliders"}


def _modules() -> list[tuple[str, Path]]:
    out = []
    for package in codeversion.PROJECT:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out.append((name, path))
    return out


MODULES = _modules()


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _docstrings(tree: ast.AST) -> set[int]:
    """ids of the string constants that are docstrings."""
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def test_every_package_imports_only_what_the_architecture_allows():
    broken = []
    for name, _ in MODULES:
        for package, forbidden in FORBIDDEN.items():
            if not _under(name, package):
                continue
            for dep in codeversion.imports(name):
                for prefix in forbidden:
                    if _under(dep, prefix) and not _under(dep, package) and (name, prefix) not in ALLOWED:
                        broken.append(f"{name} imports {dep} ({package} may not import {prefix})")
    # A stage meets other stages only through channels.
    for name, _ in MODULES:
        if _under(name, "stages") and name != "stages":
            own = ".".join(name.split(".")[:2])
            broken += [f"{name} imports {dep} (a stage imports no other stage)" for dep in codeversion.imports(name)
                       if _under(dep, "stages") and dep != "stages" and not _under(dep, own)]
    assert not broken, "\n".join(sorted(set(broken)))


def test_only_the_catalogue_spells_a_topic():
    topics = set(catalogue.ALL)
    found = []
    for name, path in MODULES:
        if name == "pipeline.catalogue":
            continue
        tree = ast.parse(path.read_text())
        docs = _docstrings(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs \
                    and node.value in topics:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert not found, "topics spelled outside pipeline/catalogue.py:\n" + "\n".join(found)


def test_no_stage_or_kernel_loads_a_model():
    found = []
    for name, path in MODULES:
        if not (_under(name, "stages") or _under(name, "pipeline.kernels")):
            continue
        if name.endswith(".workers"):
            # A kernel's worker processes build their own model from a LoadedModel's file and
            # digest (pipeline.parallel.workers factories): a worker's copy, not a stage opening a file.
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in MODEL_LOADERS and \
                    isinstance(node.value, ast.Name) and node.value.id == "model":
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: model.{node.attr}")
            if isinstance(node, ast.ImportFrom) and (node.module or "").endswith("model"):
                found += [f"{path.relative_to(ROOT)}:{node.lineno}: imports {a.name}" for a in node.names
                          if a.name in MODEL_LOADERS]
    assert not found, "\n".join(found)


@pytest.mark.parametrize("name, path", MODULES, ids=[m for m, _ in MODULES])
def test_modules_are_small_enough_to_read_in_one_sitting(name, path):
    lines = len(path.read_text().splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(ROOT)} has {lines} lines (at most {MAX_LINES})"


def test_only_the_model_module_imports_opensim():
    """OpenSim is loaded one way (pipeline.models.model.opensim: its log file off, so that no load writes
    into the dataset); a module importing it directly could load it first."""
    found = []
    for name, path in MODULES:
        if name == "pipeline.models.model":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            found += [f"{path.relative_to(ROOT)}:{node.lineno}" for n in names if n.split(".")[0] == "opensim"]
    assert not found, "\n".join(found)
