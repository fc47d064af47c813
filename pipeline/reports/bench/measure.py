"""Measuring one command of ``pipeline bench session``: run it to its end in a process of its own
and report its wall time, CPU time and peak memory (:func:`measure`).

- ``wall_s``: wall-clock seconds from start to exit (``time.perf_counter``).
- ``cpu_s``: user + system CPU seconds of the process and of every descendant it waited for
  (``os.wait4``'s rusage), e.g. the RMR stage's worker processes.
- ``peak_rss_mb``: the rusage's ``ru_maxrss``. Linux reports there the largest peak of the process
  and of each descendant it waited for: a maximum over the processes, not their sum. (Its floor is
  the ~10 MB of the small launcher each command is started from, see ``_LAUNCHER``.)
- ``peak_tree_mb``: the peak of the summed resident memory of the process and all its living
  descendants, sampled from ``/proc`` every ``SAMPLE_INTERVAL_S``: what the machine must hold.
  Pages shared between processes (libraries, copy-on-write) count once per process, so it is an
  upper bound; a peak shorter than the sampling interval can be missed.

MB are 1e6 bytes.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Mapping, Sequence

from pipeline.errors import PipelineError

MB = 1e6  # bytes
SAMPLE_INTERVAL_S = 0.05  # how often the process tree's memory is sampled
_PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


@dataclass(frozen=True)
class Measurement:
    """One finished process: times in seconds, memory in MB (1e6 bytes)."""

    wall_s: float
    cpu_s: float
    peak_rss_mb: float
    peak_tree_mb: float
    exit_code: int
    stderr_tail: str  # the last non-empty line it wrote to stderr ("" if none)


def tree_rss_bytes(root: int) -> int:
    """The resident memory of process ``root`` and all its descendants now, summed, in bytes
    (0 once it has ended). One pass over ``/proc``: each process's parent and resident pages
    come from its ``stat`` line."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                line = f.read()
        except OSError:  # it ended while we looked
            continue
        # After "pid (comm) ", whose comm may hold spaces and parentheses: state, ppid, ...,
        # with rss (in pages) the 24th field of the line, the 22nd after the name.
        fields = line[line.rindex(b")") + 2:].split()
        pid = int(entry.name)
        rss[pid] = int(fields[21]) * _PAGE_BYTES
        children.setdefault(int(fields[1]), []).append(pid)
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, ()))
    return total


class _TreePeak:
    """Samples :func:`tree_rss_bytes` of one process in a thread while the block runs."""

    def __init__(self, root: int, interval_s: float):
        self.root, self.interval_s = root, interval_s
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"tree-peak-{root}", daemon=True)

    def _loop(self) -> None:
        while True:
            self.peak_bytes = max(self.peak_bytes, tree_rss_bytes(self.root))
            if self._stop.wait(self.interval_s):
                return

    def __enter__(self) -> "_TreePeak":
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()


def _last_line(stream: IO[bytes]) -> str:
    stream.seek(0)
    lines = [line.strip() for line in stream.read().decode(errors="replace").splitlines() if line.strip()]
    return lines[-1][:400] if lines else ""


# Starts the command and reaps it, from a small interpreter of its own. Linux starts a child's
# ru_maxrss at the high-water mark of the process it was started from (exec records the old
# address space's peak; with vfork that is the parent's own), so a command started straight from
# the bench process (numpy, pandas, rich imported: about 180 MB) would never report less than
# that. From here the floor is this interpreter's ~10 MB. The first line on the report pipe is
# the command's pid (for the tree sampler), then its rusage as JSON.
_LAUNCHER = r"""
import json, os, sys, time
argv, report = json.loads(sys.argv[1]), int(sys.argv[2])
os.set_inheritable(report, False)
start = time.perf_counter()
pid = os.posix_spawnp(argv[0], argv, os.environ)
os.write(report, b"%d\n" % pid)
_, status, ru = os.wait4(pid, 0)
wall = time.perf_counter() - start
os.write(report, json.dumps({"wall_s": wall, "exit_code": os.waitstatus_to_exitcode(status),
                             "cpu_s": ru.ru_utime + ru.ru_stime, "maxrss_kib": ru.ru_maxrss}).encode())
"""


def measure(argv: Sequence[str], cwd: Path, env: Mapping[str, str] | None = None,
            stdout: Path | None = None, stderr: Path | None = None,
            interval_s: float = SAMPLE_INTERVAL_S) -> Measurement:
    """Run ``argv`` (``argv[0]`` looked up on PATH) in ``cwd`` to its end and measure it (see the
    module's description).

    ``stdout``/``stderr``: files for its output (default: stdout discarded, stderr kept only for
    its last line). The command is started and reaped with ``os.wait4`` by a small launcher
    process, so its ``ru_maxrss`` is its own (and its waited-for descendants'), not this
    process's; ``wall_s`` runs from its start to its exit.
    """
    with contextlib.ExitStack() as stack:
        out = stack.enter_context(open(stdout, "wb")) if stdout else subprocess.DEVNULL
        err = stack.enter_context(open(stderr, "w+b") if stderr else tempfile.TemporaryFile())
        read_end, write_end = os.pipe()
        try:
            launcher = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", _LAUNCHER, json.dumps(list(argv)), str(write_end)],
                cwd=cwd, env=None if env is None else dict(env), stdin=subprocess.DEVNULL, stdout=out,
                stderr=err, pass_fds=(write_end,))
        finally:
            os.close(write_end)
        report = stack.enter_context(os.fdopen(read_end, "rb"))
        pid = None
        try:
            first = report.readline()
            if not first.strip():
                launcher.wait()
                raise PipelineError(f"{argv[0]}: could not be started: {_last_line(err) or 'no message'}")
            pid = int(first)
            with _TreePeak(pid, interval_s) as peak:
                rest = report.read()  # until the launcher has reaped the command and exited
            launcher.wait()
        except BaseException:  # interrupted: leave no process behind
            for victim in ([pid] if pid else []) + [launcher.pid]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(victim, 9)
            launcher.wait()
            raise
        if launcher.returncode != 0 or not rest:
            raise PipelineError(f"{argv[0]}: its launcher failed (exit code {launcher.returncode}): "
                                f"{_last_line(err) or 'no message'}")
        usage = json.loads(rest)
        return Measurement(wall_s=usage["wall_s"], cpu_s=usage["cpu_s"],
                           peak_rss_mb=usage["maxrss_kib"] * 1024 / MB, peak_tree_mb=peak.peak_bytes / MB,
                           exit_code=usage["exit_code"], stderr_tail=_last_line(err))
