"""A test's helper thread whose failure fails the test: `join()` re-raises what the thread
raised (or says it is still running), and `on_fail` runs the moment it fails, to release
whatever the test's main thread waits on (a label desk, a run), so a failed assertion in
a helper ends the test with its own traceback instead of hanging it."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class Helper(threading.Thread):
    def __init__(
        self,
        target: Callable[..., Any],
        *args: Any,
        on_fail: Callable[[], Any] | None = None,
        start: bool = True,
    ) -> None:
        super().__init__(daemon=True, name=f"test-helper-{getattr(target, '__name__', '')}")
        self.fn, self.fn_args, self.on_fail = target, args, on_fail
        self.error: BaseException | None = None
        if start:
            self.start()

    def run(self) -> None:
        try:
            self.fn(*self.fn_args)
        except BaseException as err:
            self.error = err
            if self.on_fail is not None:
                self.on_fail()

    def join(self, timeout: float | None = 60) -> None:
        super().join(timeout)
        if self.error is not None:
            raise AssertionError(f"{self.name} failed: {self.error!r}") from self.error
        if self.is_alive():
            raise AssertionError(f"{self.name} is still running after {timeout} s")

    def check(self) -> None:
        """Re-raises a failure so far, without waiting."""
        if self.error is not None:
            raise AssertionError(f"{self.name} failed: {self.error!r}") from self.error


def wait_until(
    condition: Callable[[], Any], what: str, *, timeout: float = 30, check: Helper | None = None
) -> Any:
    """Polls `condition` until it returns something true, and returns that; fails the test
    naming `what` after `timeout` seconds (re-raising `check`'s failure first, if any)."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        if check is not None:
            check.check()
        got = condition()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout} s for {what}")
        time.sleep(0.005)
