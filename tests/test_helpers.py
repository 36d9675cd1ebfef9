"""The tests' own helper thread: a failure in it fails the test, at once and with its
traceback, instead of leaving the test's main thread waiting."""

from __future__ import annotations

import threading

import pytest

from tests.threads import Helper


def test_a_failing_helper_releases_the_waiter_and_its_join_raises():
    released = threading.Event()

    def person() -> None:
        assert 1 + 1 == 3, "the page showed the wrong query"

    helper = Helper(person, on_fail=released.set)
    assert released.wait(5)  # what the test waited on is let go
    with pytest.raises(AssertionError, match="the page showed the wrong query"):
        helper.join(5)


def test_a_helper_still_running_is_a_failure_not_a_pass():
    gate = threading.Event()
    helper = Helper(gate.wait)
    with pytest.raises(AssertionError, match="still running"):
        helper.join(0.05)
    gate.set()
    helper.join(5)  # done now: no error
