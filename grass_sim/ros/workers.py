# SPDX-License-Identifier: Apache-2.0
"""The node's worker threads, the rate timers that wake them, and the logging of errors that
recur in them."""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Mapping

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


class RateTimers:
    """Named timers of a node at rates [Hz] that can change at run time; 0 Hz is off."""

    def __init__(self, node: Any, names: tuple[str, ...]) -> None:
        """Timers of `node` (an `rclpy.node.Node`) called `names`, all off until `update`."""
        self._node = node
        self._timers: dict[str, Any] = dict.fromkeys(names)
        self._hz: dict[str, float] = {}

    def update(self, specs: Mapping[str, tuple[float, Callable[[], None], Any, Any]]) -> None:
        """(Re)create the timers whose rate changed since the last call.

        Args:
            specs: By name: (rate [Hz], callback, clock (None: the node clock), callback
                group).
        """
        for key, (hz, callback, clock, group) in specs.items():
            if key in self._hz and self._hz[key] == hz:
                continue
            self._hz[key] = hz
            if self._timers[key] is not None:
                self._node.destroy_timer(self._timers[key])
                self._timers[key] = None
            if hz > 0.0:
                self._timers[key] = self._node.create_timer(1.0 / hz, callback, group,
                                                            clock=clock)

    def period_s(self, key: str) -> float | None:
        """Period of timer `key` [s], or None when it is off."""
        timer = self._timers[key]
        return None if timer is None else timer.timer_period_ns * 1e-9


class OutputJobs:
    """The output worker: named jobs that timers ask for, run on one thread in their order.

    A job asked for again before it ran runs once; a job deferred runs when `stepped` says a
    step ended (so that it shares the cores with a step as little as possible).
    """

    def __init__(self, jobs: Mapping[str, Callable[[], None]],
                 on_error: Callable[[Exception], None]) -> None:
        """Start the worker thread of `jobs` (by name, in the order they run); their
        exceptions go to `on_error`."""
        self._jobs = dict(jobs)
        self._pending: set[str] = set()
        self._deferred: set[str] = set()
        self._lock = threading.Lock()
        self._worker = Worker('grass_sim outputs', self._run, on_error)

    def ask(self, job: str) -> None:
        """Have the worker run `job` as soon as it is free."""
        with self._lock:
            self._pending.add(job)
        self._worker.wake()

    def tick(self, job: str) -> Callable[[], None]:
        """A timer callback that asks for `job`."""
        return lambda: self.ask(job)

    def defer(self, job: str) -> None:
        """Ask for `job` when the next step ends (`stepped`)."""
        with self._lock:
            self._deferred.add(job)

    def stepped(self) -> None:
        """A step ended: ask for the deferred jobs."""
        with self._lock:
            jobs, self._deferred = self._deferred, set()
        for job in jobs:
            self.ask(job)

    def stop(self) -> None:
        """Let the running job finish, then end the worker thread."""
        self._worker.stop()

    def _run(self) -> None:
        with self._lock:
            jobs, self._pending = self._pending, set()
        for name, run in self._jobs.items():
            if name in jobs:
                run()
