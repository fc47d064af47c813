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
import json
import os
import tempfile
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


# What each module's source imports, by its name and content digest, kept between processes:
# parsing the ~80 modules a run's stages reach cost 0.6 s of every `pipeline run` (measured).
# An entry is a function of its key, so a stale or shared file can only be incomplete, never wrong.
_SCANNED: dict[str, list[str]] | None = None
_CHANGED = False
_CURRENT: dict[str, str] = {}  # module -> its key in this process (older keys of it are dropped on saving)


def _scanned() -> dict[str, list[str]]:
    global _SCANNED
    if _SCANNED is None:
        try:
            loaded = json.loads(_scan_file().read_text())
            _SCANNED = loaded if isinstance(loaded, dict) else {}
        except (OSError, ValueError):
            _SCANNED = {}
    return _SCANNED


def _scan_file() -> Path:
    from pipeline.models.data import cache_dir

    return cache_dir() / "code-imports.json"


def _save_scanned() -> None:
    """Keep the parsed imports for the next process (a cache that cannot be written is skipped)."""
    global _CHANGED
    if not _CHANGED or _SCANNED is None:
        return
    _CHANGED = False
    for key in [k for k in _SCANNED if k.rpartition(":")[0] in _CURRENT and _CURRENT[k.rpartition(":")[0]] != k]:
        del _SCANNED[key]  # an edited module's earlier versions
    target = _scan_file()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".code-imports-")
        with os.fdopen(fd, "w") as f:
            json.dump(_SCANNED, f)
        os.replace(tmp, target)
    except OSError:
        pass


@cache  # each stage's closure meets the same modules
def imports(name: str) -> frozenset[str]:
    """The project modules module ``name`` imports directly (with their parent packages)."""
    global _CHANGED
    path = _file(name)
    if path is None:
        return frozenset()
    source = path.read_bytes()
    key = f"{name}:{hashlib.sha256(source).hexdigest()[:24]}"
    scanned = _scanned()
    _CURRENT[name] = key
    if key not in scanned:
        scanned[key] = sorted(_imported_names(name, path, source))
        _CHANGED = True
    return frozenset(m for m in scanned[key] if _file(m) is not None) - {name}


def _imported_names(name: str, path: Path, source: bytes) -> set[str]:
    """Every module name the source imports (and its parents), project or not."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(source, str(path))):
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
    return found


@cache
def closure(name: str) -> tuple[str, ...]:
    """``name`` and every project module it reaches through imports, sorted."""
    seen, todo = {name}, [name]
    while todo:
        for dep in imports(todo.pop()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    _save_scanned()
    return tuple(sorted(m for m in seen if _file(m) is not None))


def digest(name: str) -> str:
    """SHA-256 (16 hex digits) of the source of ``closure(name)``."""
    h = hashlib.sha256()
    for module in closure(name):
        h.update(module.encode() + b"\n")
        h.update(_file(module).read_bytes())  # type: ignore[union-attr]
    return h.hexdigest()[:16]


def code_version(version: str, module: str) -> str:
    """``VERSION+DIGEST``: the digest covers ``module`` and every project module it imports."""
    return f"{version}+{digest(module)}"
