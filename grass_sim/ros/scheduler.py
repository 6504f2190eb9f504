# SPDX-License-Identifier: Apache-2.0
"""When the node steps, and how fast it achieved to (plain Python, no rclpy).

Steps follow the poses as they come, and the sim timer's ticks when poses do not come:

* a fresh pose (one no step used yet) steps once POSE_STEP_AFTER of a period has passed since
  the last step, so it need not wait for the next tick; one that comes sooner steps when that
  much has passed (`early_wait_s`);
* while poses flow (one came within FLOWING_PERIODS periods), a tick steps only if no step
  happened for FLOWING_PERIODS periods, so the steps follow the poses instead of beating
  against the timer;
* otherwise a tick steps once TICK_SLACK of a period has passed.

Every time is on the node clock in integer nanoseconds (sim time under `use_sim_time`), and
rates are in Hz; the caller supplies them, so the rules can be checked without a clock.
"""

from __future__ import annotations

import collections

from grass_sim.ros.stats import STATS_WINDOW

TICK_SLACK = 0.9
"""A sim tick steps only if at least this share of a period passed since the last step."""

POSE_STEP_AFTER = 0.75
"""A fresh pose steps at once if at least this share of a period passed since the last step."""

FLOWING_PERIODS = 1.5
"""Poses flow while one came within this many sim periods; ticks then step only after as
many periods without a step."""

MAX_DT_S = 0.1
"""A step advances at most max(MAX_DT_S, 2 periods) of simulated time [s], however long the
node clock ran since the last step."""

RATE_WINDOW_NS = 2_000_000_000
"""The achieved step rate (`step_rate_hz` in the stats) is counted over this much of the node
clock [ns]."""

BEHIND_SHARE = 0.9
"""The node is `behind` when it achieves less than this share of `sim_rate_hz`."""


class StepScheduler:
    """Decides when to step and keeps the times of the last steps for the achieved rate.

    Not thread-safe by itself: the node's step worker is the one that calls `due`,
    `early_wait_s`, `begin_step` and `stepped`.
    """

    def __init__(self, window: int = STATS_WINDOW) -> None:
        """Keep the times of the last `window` steps for `rate`."""
        self.last_step_ns: int | None = None
        """Node-clock time of the last step [ns]; None before the first step and after a
        reset or a change of clock (the next step then comes at once, one period long)."""
        self._step_clock: collections.deque[int] = collections.deque(maxlen=window)

    def due(self, now_ns: int, sim_hz: float, *, tick: bool, pose_waits: bool,
            newest_pose_ns: int | None, reset_pending: bool = False) -> bool:
        """Whether to step at `now_ns` [ns].

        Args:
            now_ns: Node-clock time [ns].
            sim_hz: Sim rate [Hz].
            tick: Whether the sim timer ticked since the last call.
            pose_waits: Whether a pose that no step used yet waits.
            newest_pose_ns: Node-clock time the newest pose came [ns], None if none came.
            reset_pending: Whether a reset waits (then the step comes at once).
        """
        last = self.last_step_ns
        if last is None or reset_pending:
            return True
        period_ns = 1e9 / sim_hz
        since = now_ns - last
        if pose_waits and since >= POSE_STEP_AFTER * period_ns:
            return True
        if not tick:
            return False
        newest = newest_pose_ns
        flowing = newest is not None and now_ns - newest < FLOWING_PERIODS * period_ns
        return since >= (FLOWING_PERIODS if flowing else TICK_SLACK) * period_ns

    def early_wait_s(self, now_ns: int, sim_hz: float, *, pose_waits: bool) -> float | None:
        """Seconds until a fresh pose may step (POSE_STEP_AFTER of a period after the last
        step; node-clock time, to be slept as wall time), at most one period; None when no
        pose waits or no step happened yet."""
        last = self.last_step_ns
        if last is None or not pose_waits:
            return None
        period_ns = 1e9 / sim_hz
        wait_ns = last + POSE_STEP_AFTER * period_ns - now_ns
        return min(max(wait_ns, 0.0), period_ns) * 1e-9

    def begin_step(self, now_ns: int, sim_hz: float) -> float | None:
        """Start a step at `now_ns` [ns]: its dt [s], or None (and no step) when the clock did
        not advance since the last one.

        dt is the node-clock time since the last step, at most max(MAX_DT_S, 2 periods), and
        one period for the first step.
        """
        period = (1e9 / sim_hz) * 1e-9      # as the node always computed it, to the last bit
        last = self.last_step_ns
        dt = period if last is None else min((now_ns - last) * 1e-9, max(MAX_DT_S, 2.0 * period))
        if dt <= 0.0:
            return None
        self.last_step_ns = now_ns
        return dt

    def stepped(self, now_ns: int) -> None:
        """Count a step done at node-clock time `now_ns` [ns] in the achieved rate."""
        self._step_clock.append(now_ns)

    def restart_rate(self) -> None:
        """Forget the steps counted so far (the clock jumped: the rate starts again)."""
        self._step_clock.clear()

    def rate(self, now_ns: int, sim_hz: float) -> tuple[float, bool]:
        """(steps per second of node clock over the last RATE_WINDOW_NS [Hz], whether that is
        short of BEHIND_SHARE of `sim_hz`: the steps cannot keep up).

        Counted on the node clock, so under `use_sim_time` a stopped clock is not "behind".
        Until the clock has run a whole window since the first step counted, the rate is over
        the time since then, and the node is not behind.
        """
        stamps = list(self._step_clock)
        if not stamps:
            return 0.0, False
        start = max(now_ns - RATE_WINDOW_NS, stamps[0])
        span_ns = now_ns - start
        if span_ns <= 0:
            return 0.0, False
        count = sum(1 for t in stamps if t > start)
        rate = count * 1e9 / span_ns
        full = now_ns - stamps[0] >= RATE_WINDOW_NS
        return rate, bool(full and rate < BEHIND_SHARE * sim_hz)
