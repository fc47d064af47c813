"""One way to write a file so that readers see the old one or the whole new one, never a part."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from pipeline.errors import PipelineError


@contextmanager
def replacing(out: str | Path, suffix: str = ".partial") -> Iterator[Path]:
    """A temporary path beside ``out`` to write to; renamed onto ``out`` (mode 0644) when the
    block ends normally, removed when it raises."""
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        # The name's first 200 characters: the temporary name adds about 20 to it, and a file
        # system takes 255, so a long name the system allows is not refused for its temporary.
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name[:200]}.", suffix=suffix, dir=out.parent)
    except OSError as exc:  # a read-only place, /proc, a name too long for the file system
        raise PipelineError(f"{out}: cannot be written there ({exc.strerror or exc})") from None
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
