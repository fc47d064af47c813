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
    ("pipeline/models/strain_tables.py", {"kinematics", "forces", "strain", "maps"}),  # tables; the robot shoulder takes its GH coordinate names
    ("pipeline/store/channel.py", {"kinematics", "forces", "rmr", "strain", "maps"}),  # every stage's data type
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
