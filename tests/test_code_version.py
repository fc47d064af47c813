"""A stage's code version covers every project module it imports: editing a helper in a copy of
the project makes exactly the stages that use it stale."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
VERSIONS = ("import json; from stages import registry; "
            "print(json.dumps({s.name: s.code_version for s in registry()}))")


def _versions(root: Path) -> dict[str, str]:
    result = subprocess.run([sys.executable, "-c", VERSIONS], cwd=root, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    copy = tmp_path_factory.mktemp("project")
    for package in ("pipeline", "stages", "schemas"):
        shutil.copytree(ROOT / package, copy / package, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


@pytest.mark.slow
@pytest.mark.parametrize("helper, stale", [
    ("pipeline/kernels/dsp.py", {"kinematics", "forces"}),  # the filters
    ("pipeline/robot/session.py", {"kinematics", "forces"}),  # the brace calibration
    ("pipeline/models/strain_tables.py", {"kinematics", "forces", "strain", "maps", "guidance"}),  # tables; the robot shoulder takes its GH coordinate names
    ("pipeline/store/channel.py", {"kinematics", "forces", "rmr", "strain", "maps", "guidance"}),  # every stage's data type
    ("pipeline/views/batch.py", set()),  # no stage draws
])
def test_editing_a_helper_makes_exactly_its_dependent_stages_stale(project, helper, stale):
    before = _versions(project)
    # The copy really is what runs: its code versions are those of this checkout.
    assert before == _versions(ROOT)
    path = project / helper
    original = path.read_text()
    try:
        path.write_text(original + "\n# an edit\n")
        after = _versions(project)
    finally:
        path.write_text(original)
    assert {name for name in before if before[name] != after[name]} == stale


def test_the_imports_parsed_are_kept_by_module_and_content(tmp_path, monkeypatch):
    """A module's imports are parsed once and kept between processes, under its name and the
    digest of its source: a kept entry is used as it is, and a source that changed is parsed again."""
    from pipeline.runner import codeversion

    monkeypatch.setattr(codeversion, "_scan_file", lambda: tmp_path / "code-imports.json")
    monkeypatch.setattr(codeversion, "_SCANNED", None)
    monkeypatch.setattr(codeversion, "_CURRENT", {})
    codeversion.imports.cache_clear()
    try:
        parsed = codeversion.imports("pipeline.kernels.maps")
        assert "pipeline.kernels.tables" in parsed and "pipeline.catalogue" in parsed
        codeversion.closure.cache_clear()
        codeversion.closure("pipeline.kernels.maps")  # saves what it parsed
        kept = json.loads((tmp_path / "code-imports.json").read_text())
        key = next(k for k in kept if k.startswith("pipeline.kernels.maps:"))
        assert set(kept[key]) >= parsed
        # Another process finds the entry and takes it without parsing (here: an entry changed by hand).
        kept[key] = ["pipeline.catalogue"]
        (tmp_path / "code-imports.json").write_text(json.dumps(kept))
        monkeypatch.setattr(codeversion, "_SCANNED", None)
        codeversion.imports.cache_clear()
        assert codeversion.imports("pipeline.kernels.maps") == {"pipeline.catalogue"}
        # An entry under another digest (the module as it was before an edit) is not this source's.
        (tmp_path / "code-imports.json").write_text(json.dumps({key.rpartition(":")[0] + ":" + "x" * 24: ["pipeline.catalogue"]}))
        monkeypatch.setattr(codeversion, "_SCANNED", None)
        codeversion.imports.cache_clear()
        assert codeversion.imports("pipeline.kernels.maps") == parsed
    finally:
        codeversion.imports.cache_clear()
        codeversion.closure.cache_clear()
