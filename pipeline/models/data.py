"""The data locator: where the thoracoscapular model and the Seth 2019 dataset are.

Looked for, in order:

1. ``$PIPELINE_DATA`` (when set it must hold the dataset: a wrong setting is an error, not a
   reason to look elsewhere);
2. ``../shared/data/thoracoscapular`` next to the repository;
3. the folder ``pipeline data fetch`` downloads to (``~/.cache/shoulder-strain-pipeline``).

The files are never copied into the repository. ``pipeline data fetch`` downloads each one from
the public rmr-solver repository at its pinned commit and checks its sha256 (pooch); the list
of files, their sources and checksums is ``pipeline/models/dataset.json``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import urllib.parse
import urllib.request
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Callable

from pipeline.errors import PipelineError

ENV_VAR = "PIPELINE_DATA"
REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data" / "thoracoscapular"
MANIFEST = Path(__file__).with_name("dataset.json")
SENTINEL = "model/TSM_subject_noWeight.osim"


def fetch_cache() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "shoulder-strain-pipeline" / "thoracoscapular"


def _has_dataset(folder: Path) -> bool:
    return (folder / SENTINEL).is_file()


def root() -> Path:
    """The dataset folder, or a one-line error saying where it looked and how to fetch it."""
    env = os.environ.get(ENV_VAR)
    if env:
        folder = Path(env).expanduser()
        if _has_dataset(folder):
            return folder
        raise PipelineError(
            f"dataset not found: ${ENV_VAR}={env} has no {SENTINEL}; "
            f"run `pipeline data fetch --dest {env}` or unset {ENV_VAR}")
    for folder in (SHARED_DATA, fetch_cache()):
        if _has_dataset(folder):
            return folder
    raise PipelineError(
        f"dataset not found: looked in ${ENV_VAR} (unset), {SHARED_DATA} and {fetch_cache()}; "
        f"run `pipeline data fetch` (downloads about 33 MB) or set {ENV_VAR}")


def inside(relative: str) -> bool:
    """Whether a path relative to a folder (the dataset's, a rosbag2 bag's) stays in it: not
    absolute, no ``..`` above the folder, no NUL. Lexically: a folder made of symlinks (a copy
    of the dataset to try a damaged file) is the folder's own business. Paths read from files (a
    recording's ``model_file``, a bag's ``relative_file_paths``) are checked with this before
    they are followed."""
    if not relative or "\0" in relative or os.path.isabs(relative):
        return False
    return os.path.normpath(relative).split(os.sep)[0] != ".."


def path(relative: str) -> Path:
    """A file of the dataset by its path in the dataset folder, e.g. ``markers/ABD01.trc``."""
    folder = root()
    if not inside(relative):
        raise PipelineError(f"{relative!r}: not a path inside the dataset folder {folder} (relative, without '..')")
    p = folder / relative
    if not p.is_file():
        raise PipelineError(f"{p}: missing from the dataset in {folder} (re-fetch with `pipeline data fetch`)")
    return p


# --- fetching ----------------------------------------------------------------------------


@dataclass(frozen=True)
class RemoteFile:
    path: str  # path in the dataset folder
    source: str  # path in the source repository
    commit: str
    sha256: str
    size: int


@cache
def manifest() -> dict:
    return json.loads(MANIFEST.read_text())


def remote_files() -> list[RemoteFile]:
    return [RemoteFile(**f) for f in manifest()["files"]]


def url_for(base_url: str, item: RemoteFile) -> str:
    return f"{base_url.rstrip('/')}/{item.commit}/{urllib.parse.quote(item.source)}"


def _file_url_downloader(url: str, output_file, pooch_obj, check_only: bool = False):
    """pooch has no file:// downloader; a local mirror is how fetching is tested offline."""
    source = Path(urllib.request.url2pathname(urllib.parse.urlparse(url).path))
    if check_only:
        return source.is_file()
    if not source.is_file():
        raise FileNotFoundError(f"{url} does not exist")
    if isinstance(output_file, (str, os.PathLike)):
        shutil.copyfile(source, output_file)
    else:
        with open(source, "rb") as src:
            shutil.copyfileobj(src, output_file)


def fetch(dest: Path | None = None, base_url: str | None = None,
          progress: Callable[[RemoteFile], None] | None = None) -> Path:
    """Download every dataset file into ``dest`` (verifying sha256); returns ``dest``.

    Files already present with the right checksum are not downloaded again.
    """
    import pooch  # only needed here

    # pooch logs every download at info level; progress is shown by the caller instead.
    pooch.get_logger().setLevel("WARNING")

    env = os.environ.get(ENV_VAR)
    dest = Path(dest) if dest else (Path(env).expanduser() if env else fetch_cache())
    base_url = base_url or manifest()["base_url"]
    for item in remote_files():
        target = dest / item.path
        url = url_for(base_url, item)
        downloader = _file_url_downloader if url.startswith("file:") else None
        missing = [p for p in (target.parent, *target.parent.parents) if not p.exists()]
        try:
            pooch.retrieve(url, known_hash=f"sha256:{item.sha256}", fname=target.name,
                           path=target.parent, downloader=downloader, progressbar=False)
        except Exception as exc:
            # The files already verified stay (a fetch resumes); the folders made for this one go.
            for folder in missing:
                with contextlib.suppress(OSError):
                    folder.rmdir()  # only if empty
            if isinstance(exc, ValueError):  # pooch's checksum mismatch (it has removed the download)
                raise PipelineError(f"{item.path}: download from {url} failed its sha256 check "
                                    f"(expected {item.sha256[:16]}...)") from None
            # network, HTTP and file errors of the downloaders
            raise PipelineError(f"{item.path}: cannot download {url} ({type(exc).__name__}: {exc})") from None
        if progress:
            progress(item)
    return dest


def cache_dir() -> Path:
    """The project's cache folder (strain tables, the viewers' settings and logs):
    ``$PIPELINE_CACHE``, else the user's cache folder."""
    base = os.environ.get("PIPELINE_CACHE")
    if base:
        return Path(base).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "shoulder-strain-pipeline"
