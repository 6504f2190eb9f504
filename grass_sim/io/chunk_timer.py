# SPDX-License-Identifier: Apache-2.0
"""When the chunk in progress of a `SessionWriter` is due to close, by wall time.

A chunk is due once it has held messages for `interval_s` seconds of the monotonic clock; the
writer checks on every write, and a small daemon thread checks while no write comes, so a
killed process loses at most about `interval_s` of recording.
"""

from collections.abc import Callable
import threading
import time
from typing import ContextManager


class ChunkTimer:
    """The age of the chunk in progress, and the thread that closes it when no write comes."""

    def __init__(self, interval_s: float | None, lock: ContextManager,
                 close_if_due: Callable[[], None], name: str) -> None:
        """Set up the timer; `start()` starts its thread.

        Args:
            interval_s: Chunk age at which it is due [s] (> 0); None: never by time.
            lock: Held (by the thread) around each call of `close_if_due`.
            close_if_due: Closes the chunk if `due()`; called by the thread.
            name: The thread's name.
        """
        self.interval_s = interval_s
        self.since: float | None = None
        """Monotonic time of the first message of the chunk in progress [s], or None."""
        self._lock = lock
        self._close_if_due = close_if_due
        self._name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the checking thread (none without `interval_s`)."""
        if self.interval_s is not None:
            self._thread = threading.Thread(target=self._loop, name=self._name, daemon=True)
            self._thread.start()

    def note_message(self) -> None:
        """A message went into the chunk in progress (its age counts from the first one)."""
        if self.since is None:
            self.since = time.monotonic()

    def clear(self) -> None:
        """The chunk in progress was closed or dropped."""
        self.since = None

    def due(self) -> bool:
        """Whether the chunk in progress has held messages for `interval_s`."""
        if self.interval_s is None or self.since is None:
            return False
        return time.monotonic() - self.since >= self.interval_s

    def stop(self) -> None:
        """Make the thread end (at its next check, under the lock)."""
        self._stop.set()

    def join(self, timeout_s: float = 5.0) -> None:
        """Wait up to `timeout_s` [s] for the thread to end (not when called from it)."""
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=timeout_s)

    def _loop(self) -> None:
        """Close chunks that have waited `interval_s`, even when no write comes."""
        poll = max(0.005, min(0.1, self.interval_s / 10.0))
        while not self._stop.wait(poll):
            with self._lock:
                if self._stop.is_set():
                    return
                self._close_if_due()
