"""What code a result depends on: a module and every project module it imports, transitively.

A stage's code version (``pipeline.runner.stage.Stage.code_version``) and live mode's digest the source
of this closure, so editing a helper a stage uses (the filter in :mod:`pipeline.kernels.dsp`, the shoulder
angles, the brace calibration) makes that stage stale, and editing one it does not use leaves it
fresh. Imports are read from the source (``ast``), including imports inside functions, which the
project uses to keep start-up light; nothing is imported to find them.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from functools import cache
from pathlib import Path

PROJECT = ("pipeline", "stages", "schemas")  # top-level packages of this project


@cache
def _file(name: str) -> Path | None:
    """The source file of a project module, or None when ``name`` is not a module."""
    if name.split(".")[0] not in PROJECT:
        return None
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def is_project_module(name: str) -> bool:
    return _file(name) is not None


def _parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def imports(name: str) -> set[str]:
    """The project modules module ``name`` imports directly (with their parent packages)."""
    path = _file(name)
    if path is None:
        return set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.update(_parents(alias.name))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.update(_parents(base))
            for alias in node.names:
                found.add(f"{base}.{alias.name}")
    return {m for m in found if _file(m) is not None} - {name}


@cache
def closure(name: str) -> tuple[str, ...]:
    """``name`` and every project module it reaches through imports, sorted."""
    seen, todo = {name}, [name]
    while todo:
        for dep in imports(todo.pop()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return tuple(sorted(m for m in seen if _file(m) is not None))


def digest(name: str) -> str:
    """SHA-256 (16 hex digits) of the source of ``closure(name)``."""
    h = hashlib.sha256()
    for module in closure(name):
        h.update(module.encode() + b"\n")
        h.update(_file(module).read_bytes())  # type: ignore[union-attr]
    return h.hexdigest()[:16]
