"""Viewer processes: the native Rerun viewer and the web viewer, for a written .rrd
(:func:`spawn_native`, :func:`serve_web`) or for a live stream over gRPC (:func:`start_viewer`),
always with Rerun's analytics off (:func:`viewer_env`)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import quote

from pipeline.errors import PipelineError
from pipeline.models.data import cache_dir


class ViewerProcess(subprocess.Popen):
    """A viewer process and the file its log goes to (``log_path``: not a pipe, a full pipe would
    block the viewer), for the error message when it stops."""

    log_path: Path


def _popen(args: list[str], log: Path, **kwargs) -> ViewerProcess:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as sink:
        proc = ViewerProcess(args, env=viewer_env(), stdout=subprocess.DEVNULL, stderr=sink, **kwargs)
    proc.log_path = log
    return proc


def last_log_line(proc: ViewerProcess) -> str:
    """The last line the viewer logged ("" when none), to say why it stopped."""
    lines = proc.log_path.read_text(errors="replace").strip().splitlines()[-1:] if proc.log_path.exists() else []
    return lines[0] if lines else ""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proxy_url(web_port: int, grpc_port: int) -> str:
    """The web viewer's address, showing the stream of the gRPC server on ``grpc_port``."""
    return f"http://127.0.0.1:{web_port}/?url=" + quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")


def start_viewer(mode: str, grpc_port: int, web_port: int | None, timeout_s: float) -> tuple[ViewerProcess, str | None]:
    """Start a viewer process listening for SDKs on 127.0.0.1:grpc_port; (process, web URL or None)
    once it listens."""
    log = cache_dir() / "rerun-config" / f"live-{mode}-viewer.log"
    if mode == "web":
        web_port = web_port or free_port()
        args = ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
                "--hide-welcome-screen"]
    else:
        args = ["--bind", "127.0.0.1", "--port", str(grpc_port), "--expect-data-soon"]
    # The native viewer is the user's window: its own session, it outlives this process.
    proc = _popen([rerun_executable(), *args], log, stdin=subprocess.DEVNULL, start_new_session=mode == "spawn")
    what = "the Rerun web viewer" if mode == "web" else "the Rerun viewer"
    try:
        for port in (grpc_port, web_port) if mode == "web" and web_port else (grpc_port,):
            _wait_listening(proc, port, timeout_s, what)
        if mode == "spawn":
            # The native viewer listens before it opens its window: one that cannot (no display,
            # no GPU) exits a moment later; let that be an error here rather than a silent stream
            # into nothing.
            for _ in range(15):
                time.sleep(0.1)
                _wait_listening(proc, grpc_port, timeout_s, what)
    except BaseException:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)
        raise
    return proc, proxy_url(web_port, grpc_port) if mode == "web" and web_port else None


def _wait_listening(proc: ViewerProcess, port: int, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            last = last_log_line(proc)
            raise PipelineError(f"{what} stopped (exit {proc.returncode}){': ' + last if last else ''}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise PipelineError(f"{what} did not listen on port {port} within {timeout_s:g} s (log: {proc.log_path})")
        time.sleep(0.1)


def rerun_executable() -> str:
    """The viewer binary itself: the ``rerun`` script in the venv is a Python wrapper that runs
    it as a child, which a terminate() of the wrapper leaves running."""
    import importlib.util
    import shutil
    import sys

    spec = importlib.util.find_spec("rerun_cli")
    binary = Path(spec.origin).parent / "rerun" if spec is not None and spec.origin else None
    if binary is not None and binary.is_file() and os.access(binary, os.X_OK):
        return str(binary)
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if not found:
        raise PipelineError("the Rerun viewer (`rerun`, from rerun-sdk) is not installed; reinstall with `make venv`")
    return found


def viewer_env() -> dict[str, str]:
    """The environment for viewer processes: Rerun's analytics off, through a private config
    folder (the viewer reads ``$XDG_CONFIG_HOME/rerun/analytics.json``), so the user's own
    Rerun configuration is neither read nor changed."""
    home = cache_dir() / "rerun-config"
    config = home / "rerun" / "analytics.json"
    config.parent.mkdir(parents=True, exist_ok=True)
    config.write_text(json.dumps({"analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {},
                                  "config_file_path": str(config), "data_dir_path": str(home / "rerun" / "analytics")}))
    env = dict(os.environ)
    env["XDG_CONFIG_HOME"] = str(home)
    env["XDG_DATA_HOME"] = str(home)
    return env


def spawn_native(rrd: Path) -> subprocess.Popen:
    """Open the native viewer on a file (its own session: the user's window outlives this process)."""
    return subprocess.Popen([rerun_executable(), str(rrd)], env=viewer_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def serve_web(rrd: Path, web_port: int = 9090, grpc_port: int = 9876) -> tuple[ViewerProcess, str]:
    """Serve the web viewer and the recording on 127.0.0.1; returns (process, viewer URL)."""
    log = cache_dir() / "rerun-config" / "web-viewer.log"
    proc = _popen([rerun_executable(), "--serve-web", str(rrd), "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                   "--port", str(grpc_port), "--hide-welcome-screen"], log)
    return proc, proxy_url(web_port, grpc_port)
