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

# The layers, each a set of packages or modules (a module belongs to the longest prefix that
# names it), and the layers each may import. An allow-list: a new package belongs nowhere (and
# fails) until it is placed.
LAYERS: dict[str, tuple[str, ...]] = {
    "vocabulary": ("pipeline", "pipeline.errors", "pipeline.numbers", "pipeline.inputs", "pipeline.catalogue",
                   "pipeline.safety", "pipeline.store.channel"),
    "parallel": ("pipeline.parallel",),
    "store": ("pipeline.store", "pipeline.recording"),
    "kernels": ("pipeline.kernels",),
    "models": ("pipeline.models",),
    "robot": ("pipeline.robot",),
    "sources": ("pipeline.sources",),
    "runner": ("pipeline.runner",),
    "stages": ("stages",),
    "views": ("pipeline.views",),
    "live": ("pipeline.live",),
    "reports": ("pipeline.reports",),
    "cli": ("pipeline.cli", "pipeline.__main__"),
    "schemas": ("schemas",),
}
MAY_IMPORT: dict[str, set[str]] = {
    "schemas": set(),
    "vocabulary": {"schemas"},
    "parallel": {"vocabulary"},
    "store": {"vocabulary", "schemas"},
    # The kernels take typed inputs (a loaded model hands them OpenSim, a session its arm and
    # calibration); their matrix helpers run in processes of the one protocol.
    "kernels": {"vocabulary", "parallel"},
    "models": {"vocabulary", "parallel", "store", "kernels"},
    "robot": {"vocabulary", "store", "kernels", "models"},
    "sources": {"vocabulary", "store", "kernels", "models", "robot"},
    "runner": {"vocabulary", "parallel", "store", "models"},
    "stages": {"vocabulary", "kernels", "models", "robot", "runner"},
    # The offline view is a sink the runner runs, declared as a stage is (pipeline.runner.stage).
    "views": {"vocabulary", "parallel", "store", "kernels", "models", "robot", "runner"},
    "live": {"vocabulary", "parallel", "store", "kernels", "models", "robot", "sources", "runner", "stages", "views"},
    "reports": {"vocabulary", "parallel", "store", "kernels", "models", "robot", "sources", "runner", "stages",
                "views", "live"},
    "cli": set(LAYERS) - {"cli"},
}
# Imports across the allow-list still to be removed: none. The list may only shrink; an entry
# that no longer happens fails the test below.
NOT_YET_BELOW: set[tuple[str, str]] = set()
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


def layer(name: str) -> str | None:
    best = max((p for prefixes in LAYERS.values() for p in prefixes if _under(name, p)), key=len, default=None)
    return next((lay for lay, prefixes in LAYERS.items() if best in prefixes), None)


def test_every_module_belongs_to_a_layer():
    assert not [name for name, _ in MODULES if layer(name) is None]


def _namespace(name: str) -> bool:
    """A package whose ``__init__`` imports nothing: importing a module of it is no dependency on it."""
    path = ROOT.joinpath(*name.split("."), "__init__.py")
    return path.exists() and not codeversion.imports(name)


def test_each_layer_imports_only_the_layers_below_it_that_it_is_allowed():
    broken, tolerated = [], set()
    for name, _ in MODULES:
        own = layer(name)
        for dep in codeversion.imports(name):
            theirs = layer(dep)
            if theirs == own or theirs in MAY_IMPORT[own] or _namespace(dep):
                continue
            if (name, dep) in NOT_YET_BELOW:
                tolerated.add((name, dep))
                continue
            broken.append(f"{name} ({own}) imports {dep} ({theirs})")
    broken += [f"{a} no longer imports {b}: take it off NOT_YET_BELOW" for a, b in sorted(NOT_YET_BELOW - tolerated)]
    # Outside stages/, a stage is found through the registry (stages.registry, stages.stage).
    broken += [f"{name} imports {dep} (outside stages/, stages come from the registry)" for name, _ in MODULES
               if not _under(name, "stages") for dep in codeversion.imports(name) if _under(dep, "stages") and dep != "stages"]
    # A stage meets other stages only through channels.
    for name, _ in MODULES:
        if _under(name, "stages") and name != "stages":
            own_stage = ".".join(name.split(".")[:2])
            broken += [f"{name} imports {dep} (a stage imports no other stage)" for dep in codeversion.imports(name)
                       if _under(dep, "stages") and dep != "stages" and not _under(dep, own_stage)]
    assert not broken, "\n".join(sorted(set(broken)))


def test_the_allowed_imports_have_no_cycle():
    """The allow-list is a partial order, so that the layers have a bottom and a top."""
    seen: dict[str, int] = {}

    def visit(lay: str, path: tuple[str, ...]) -> None:
        assert lay not in path, " -> ".join(path + (lay,))
        if seen.get(lay) == 2:
            return
        for below in MAY_IMPORT[lay]:
            visit(below, path + (lay,))
        seen[lay] = 2

    for lay in LAYERS:
        visit(lay, ())


def test_no_module_imports_itself_back_through_others():
    # A module importing from its own package (``from pkg.sibling import x`` runs ``pkg``'s
    # __init__ first) is how packages work, not a cycle: those edges are left out here, so that
    # the answer does not depend on which module the walk starts from.
    graph = {name: {d for d in codeversion.imports(name) if not _under(name, d)} for name, _ in MODULES}
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for dep in graph.get(node, ()):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[node] = 2

    for name in graph:
        if name not in state:
            visit(name, [])
    assert not cycles, "\n".join(cycles)


# The calls that make a catalogue entry: a plugin stage's module names its own channels with
# them (``catalogue.register(catalogue.ChannelSpec("/a/topic", ...))``).
ENTRY_CALLS = {"register", "ChannelSpec"}


def _called(node: ast.AST) -> str | None:
    """The name a call calls (``f(...)``, ``module.f(...)``), None for anything else."""
    if not isinstance(node, ast.Call):
        return None
    return getattr(node.func, "attr", None) or getattr(node.func, "id", None)


def _entry_strings(tree: ast.AST) -> set[int]:
    """ids of the string constants inside a catalogue entry's call."""
    return {id(n) for call in ast.walk(tree) if _called(call) in ENTRY_CALLS for n in ast.walk(call)
            if isinstance(n, ast.Constant) and isinstance(n.value, str)}


def _entry_topics(tree: ast.AST) -> set[str]:
    """The topics a module's catalogue entries name (a ChannelSpec's first argument)."""
    topics = set()
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and _called(call) == "ChannelSpec":
            given = call.args[:1] + [k.value for k in call.keywords if k.arg == "topic"]
            topics |= {a.value for a in given if isinstance(a, ast.Constant) and isinstance(a.value, str)}
    return topics


def _may_make_entries(name: str) -> bool:
    """A stage's module, or a test's plugin stage (tests/plugin_*.py): the catalogue entries of a
    stage a plugin adds are in its own module."""
    return (_under(name, "stages") and name != "stages") or name.startswith("tests.plugin_")


def test_only_the_catalogue_spells_a_topic():
    """In the code and in the tests: a renamed channel is renamed in one place (the catalogue, or
    the plugin stage's module whose entry it is)."""
    tests = [(f"tests.{path.stem}", path) for path in sorted((ROOT / "tests").glob("*.py"))]
    trees = {name: (path, ast.parse(path.read_text())) for name, path in MODULES + tests if name != "pipeline.catalogue"}
    plugins = {name for name in trees if _may_make_entries(name)}
    entries = {name: _entry_strings(tree) if name in plugins else set() for name, (_, tree) in trees.items()}
    # A plugin's topics count whether or not this process imported the plugin.
    topics = set(catalogue.ALL).union(*(_entry_topics(trees[name][1]) for name in plugins))
    topics |= {catalogue.LIVE_PREFIX + t for t in topics if not t.startswith(catalogue.LIVE_PREFIX + "/")}  # live twins
    found = []
    for name, (path, tree) in trees.items():
        skip = _docstrings(tree) | entries[name]
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip \
                    and node.value in topics:
                found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value!r}")
    assert not found, "topics spelled outside pipeline/catalogue.py and plugins' entries:\n" + "\n".join(found)


def test_a_plugins_entry_is_the_one_place_outside_the_catalogue_a_topic_may_be_spelled():
    entry = 'EFFORT = catalogue.register(catalogue.ChannelSpec("/example/total", "pipeline.Scalars", ("sum",), "1", "frame"))'
    strays = ['x = "/example/total"', 'f(catalogue.spec("/example/total"))']
    assert _entry_strings(ast.parse(entry)) and all(not _entry_strings(ast.parse(s)) for s in strays)
    assert _entry_topics(ast.parse(entry)) == {"/example/total"}
    assert _may_make_entries("stages.effort") and _may_make_entries("tests.plugin_effort")
    assert not any(_may_make_entries(n) for n in ("stages", "pipeline.views.batch", "tests.test_view"))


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
