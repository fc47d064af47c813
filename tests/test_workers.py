"""The one worker protocol: requests answered in order, errors as one line, a death noticed."""

import os

import pytest

from pipeline.parallel.workers import Worker, WorkerError


def square_factory(offset):
    if offset < 0:
        raise ValueError("offset must not be negative")

    def handle(request):
        if request == "pid":
            return os.getpid()
        if request == "boom":
            raise RuntimeError("boom\nsecond line")
        return request * request + offset

    return handle


def test_requests_are_answered_in_order_and_errors_are_one_line():
    w = Worker(f"{__name__}.square_factory", 1, name="test worker")
    try:
        for k in range(5):
            w.send(k)
        assert [w.recv() for _ in range(5)] == [1, 2, 5, 10, 17]
        assert w.call("pid") != os.getpid()
        with pytest.raises(WorkerError, match=r"^test worker failed \(RuntimeError: boom\)$"):
            w.call("boom")
        assert w.call(3) == 10  # a failed request leaves the worker serving
    finally:
        w.close()
    assert not w.alive


def test_a_factory_error_and_a_dead_worker_are_worker_errors():
    with pytest.raises(WorkerError, match=r"could not start \(ValueError: offset must not be negative\)"):
        Worker(f"{__name__}.square_factory", -1, name="test worker")
    w = Worker(f"{__name__}.square_factory", 0, name="test worker")
    w.kill()
    with pytest.raises(WorkerError, match="died"):
        w.call(2)
    w.close()


def test_a_posted_request_gets_no_reply_and_its_error_ends_the_worker():
    w = Worker(f"{__name__}.square_factory", 0, name="test worker")
    w.post(4)
    assert w.call(2) == 4  # the posted request's reply was dropped
    w.post("boom")
    with pytest.raises(WorkerError, match=r"failed \(RuntimeError: boom\)"):
        w.recv()
    assert w.close() is None
    w = Worker(f"{__name__}.square_factory", 0, name="test worker")
    w.post("boom")
    w.proc.join(5)
    assert w.close() == "RuntimeError: boom"
