# SPDX-License-Identifier: Apache-2.0
"""The node's worker threads and the logging of errors that recur in them."""

from __future__ import annotations

import threading
import time
from typing import Callable

ERROR_REPORT_S = 5.0
"""A worker error that keeps recurring is logged again at most this often [s], with the count."""


class RepeatedErrors:
    """Logs each kind of error the first time it happens, then at most once per `interval_s`
    with how often it recurred meanwhile, so that a failure repeated every step neither floods
    the log nor hides behind a throttle."""

    def __init__(self, log: Callable[[str], None], interval_s: float = ERROR_REPORT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        """Log through `log`; `interval_s` [s] is measured on `clock` (monotonic seconds)."""
        self._log, self._interval_s, self._clock = log, interval_s, clock
        self._seen: dict[str, tuple[float, int]] = {}   # text -> (last logged [s], unlogged)
        self._lock = threading.Lock()
        self.total = 0
        """Errors reported since the start."""

    def report(self, text: str) -> None:
        """Count one error; log it unless the same text was logged less than interval_s ago."""
        now = self._clock()
        with self._lock:
            self.total += 1
            last, unlogged = self._seen.get(text, (None, 0))
            if last is not None and now - last < self._interval_s:
                self._seen[text] = (last, unlogged + 1)
                return
            self._seen[text] = (now, 0)
        again = f' (and {unlogged} more times in the last {now - last:.0f} s)' if unlogged else ''
        self._log(text + again)


class Worker:
    """A daemon thread that runs `job()` after `wake()` (wake-ups while it runs coalesce).

    The node's timers and subscriptions only set flags and wake a worker, so no executor
    callback runs long. (A long callback makes rclpy 7.1.6's executors spin on the ready
    timers of its busy callback group, holding the GIL, which stretched steps many times
    over.)
    """

    def __init__(self, name: str, job: Callable[[], None],
                 on_error: Callable[[Exception], None]) -> None:
        """Start the thread `name`; it runs `job`, passing its exceptions to `on_error`."""
        self._job, self._on_error = job, on_error
        self._event = threading.Event()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Run the job (again) as soon as the thread is free."""
        self._event.set()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Let the running job finish, then end the thread (waiting at most `timeout_s` [s])."""
        self._stopping = True
        self._event.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            self._event.wait()
            self._event.clear()
            if self._stopping:
                return
            try:
                self._job()
            except Exception as exc:  # noqa: BLE001 - a worker must survive and report
                self._on_error(exc)
