"""The demo's parent and its side processes: a side's failure reaches the parent, traceback and all."""

import logging
import multiprocessing
import signal
import threading

import pytest

from dualtwin.errors import DualTwinError
from dualtwin.experiments.demo import DemoConfig, _operator_process, child_failed


@pytest.fixture
def keep_sigint():
    handler = signal.getsignal(signal.SIGINT)  # a side's body ignores Ctrl-C, as its process must
    yield
    signal.signal(signal.SIGINT, handler)


def test_a_side_that_fails_names_its_exception_and_the_parents_log_holds_its_traceback(caplog, keep_sigint):
    out = multiprocessing.get_context("spawn").Queue()  # the failure crosses the same kind of queue
    _operator_process(
        DemoConfig(device="mouse"), None, ("127.0.0.1", 9), 1.0, out, threading.Event(), threading.Event()
    )
    kind, failure = out.get(timeout=30)
    assert kind == "error"
    with caplog.at_level(logging.ERROR, logger="dualtwin"):
        error = child_failed(failure)
    assert isinstance(error, DualTwinError)
    assert (
        str(error)
        == "operator side: ConfigError: --device must be spiral, touch, replay:FILE or console, got 'mouse'"
    )
    (record,) = caplog.records
    assert record.name == "dualtwin.experiments.demo" and record.levelno == logging.ERROR
    assert "Traceback (most recent call last)" in record.getMessage()
    assert "in stylus_device" in record.getMessage()  # where it was raised, in the child
