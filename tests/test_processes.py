import os

from pipeline.parallel import processes


def _blas_threads(conn):
    conn.send(os.environ.get(processes.BLAS_THREADS))


def test_helpers_start_with_single_threaded_blas_and_the_parent_keeps_its_setting(monkeypatch):
    monkeypatch.delenv(processes.BLAS_THREADS, raising=False)
    ctx = processes.context()
    parent, child = ctx.Pipe()
    proc = processes.start(_blas_threads, child)
    assert proc.daemon and parent.recv() == "1"
    proc.join(timeout=30)
    assert processes.BLAS_THREADS not in os.environ
    # A user's own setting wins, and stays.
    monkeypatch.setenv(processes.BLAS_THREADS, "2")
    proc = ctx.Process(target=_blas_threads, args=(child,))
    with processes.single_threaded_blas():
        proc.start()
    assert parent.recv() == "2"
    proc.join(timeout=30)
    assert os.environ[processes.BLAS_THREADS] == "2"
