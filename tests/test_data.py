import hashlib

import pytest

from pipeline.models import data
from pipeline.errors import PipelineError

from conftest import assert_one_line_error, run_cli


def test_locator_prefers_the_environment_variable(tmp_path, monkeypatch, data_root):
    monkeypatch.setenv(data.ENV_VAR, str(data_root))
    assert data.root() == data_root
    monkeypatch.setenv(data.ENV_VAR, str(tmp_path / "nowhere"))
    with pytest.raises(PipelineError, match=r"\$PIPELINE_DATA=.*nowhere has no model/TSM_subject_noWeight.osim"):
        data.root()


def test_locator_falls_back_to_shared_then_says_where_it_looked(tmp_path, monkeypatch):
    monkeypatch.delenv(data.ENV_VAR, raising=False)
    assert data.root() == data.SHARED_DATA
    monkeypatch.setattr(data, "SHARED_DATA", tmp_path / "no-shared")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    with pytest.raises(PipelineError) as info:
        data.root()
    message = str(info.value)
    assert "no-shared" in message and str(tmp_path / "cache") in message and "pipeline data fetch" in message


def test_missing_dataset_on_the_command_line(tmp_path):
    result = run_cli("ingest", "seth2019", "--trial", "ABD01", "--out", str(tmp_path / "o"),
                     env={data.ENV_VAR: str(tmp_path / "empty")})
    assert_one_line_error(result, "dataset not found", "pipeline data fetch")


def test_manifest_covers_the_dataset_with_its_checksums(data_root):
    files = data.remote_files()
    local = {p.relative_to(data_root).as_posix() for p in data_root.rglob("*") if p.is_file()} - {"README.md"}
    assert {f.path for f in files} == local
    for f in files[:: 7]:
        assert hashlib.sha256((data_root / f.path).read_bytes()).hexdigest() == f.sha256
    assert all(len(f.commit) == 40 for f in files)


def _mirror(tmp_path, data_root):
    """A file:// copy of the source repository layout: <commit>/<path in the repository>."""
    mirror = tmp_path / "mirror"
    for f in data.remote_files():
        target = mirror / f.commit / f.source
        target.parent.mkdir(parents=True, exist_ok=True)
        target.symlink_to(data_root / f.path)
    return mirror


def test_fetch_from_a_local_mirror_verifies_checksums(tmp_path, data_root, monkeypatch):
    mirror = _mirror(tmp_path, data_root)
    dest = tmp_path / "fetched"
    result = run_cli("data", "fetch", "--dest", str(dest), "--base-url", mirror.as_uri())
    assert result.returncode == 0, result.stderr
    for f in data.remote_files():
        assert (dest / f.path).read_bytes() == (data_root / f.path).read_bytes()
    monkeypatch.setenv(data.ENV_VAR, str(dest))
    assert data.root() == dest

    # A file that differs from its checksum is refused, and named.
    bad = data.remote_files()[5]
    link = mirror / bad.commit / bad.source
    link.unlink()
    link.write_bytes(b"tampered")
    result = run_cli("data", "fetch", "--dest", str(tmp_path / "fetched2"), "--base-url", mirror.as_uri())
    assert_one_line_error(result, bad.path, "sha256")
    assert not (tmp_path / "fetched2" / bad.path).exists()


def test_a_fetch_that_cannot_start_leaves_no_folders(tmp_path):
    # The files a fetch verified stay for the next one; the folders made for a failed one do not.
    dest = tmp_path / "dest"
    result = run_cli("data", "fetch", "--dest", str(dest), "--base-url", (tmp_path / "no-mirror").as_uri())
    assert_one_line_error(result, "cannot download")
    assert list(tmp_path.iterdir()) == []
