# SPDX-License-Identifier: Apache-2.0
"""The node's step scheduling rules (`grass_sim.ros.scheduler`), without rclpy or a clock.

Every time is node-clock nanoseconds chosen by the test; the expectations are worked out by
hand from the rules at a sim rate of 50 Hz (a period of 20 ms).
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from grass_sim.ros.scheduler import StepScheduler

MS = 1_000_000                        # one millisecond [ns]
HZ = 50.0                             # sim rate [Hz]: a period of 20 ms
T0 = 1_000 * MS                       # node-clock time of the last step [ns]


def stepped_at(t_ns: int) -> StepScheduler:
    """A scheduler whose last step was at `t_ns` [ns]."""
    scheduler = StepScheduler()
    assert scheduler.begin_step(t_ns, HZ) is not None
    scheduler.stepped(t_ns)
    return scheduler


def test_the_module_imports_no_rclpy() -> None:
    code = ('import sys\n'
            "sys.modules['rclpy'] = None\n"          # any import of rclpy now fails
            'import grass_sim.ros.scheduler\n'
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy'))\n")
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "['rclpy']"      # only the blocker itself


def test_the_first_step_comes_at_once_with_one_period() -> None:
    scheduler = StepScheduler()
    assert scheduler.due(T0, HZ, tick=False, pose_waits=False, newest_pose_ns=None)
    assert scheduler.early_wait_s(T0, HZ, pose_waits=True) is None
    assert scheduler.begin_step(T0, HZ) == pytest.approx(0.020)
    assert scheduler.last_step_ns == T0


def test_a_pending_reset_steps_at_once() -> None:
    scheduler = stepped_at(T0)
    assert scheduler.due(T0 + 1 * MS, HZ, tick=False, pose_waits=False, newest_pose_ns=None,
                         reset_pending=True)


def test_a_fresh_pose_steps_once_three_quarters_of_a_period_passed() -> None:
    scheduler = stepped_at(T0)
    newest = T0 + 14 * MS
    # 3/4 of 20 ms = 15 ms, with or without a tick
    for tick in (False, True):
        assert not scheduler.due(T0 + 14 * MS, HZ, tick=tick, pose_waits=True,
                                 newest_pose_ns=newest)
        assert scheduler.due(T0 + 15 * MS, HZ, tick=tick, pose_waits=True,
                             newest_pose_ns=newest)
    # without a fresh pose and without a tick nothing steps, however long it has been
    assert not scheduler.due(T0 + 500 * MS, HZ, tick=False, pose_waits=False,
                             newest_pose_ns=newest)


def test_an_early_pose_waits_until_three_quarters_of_a_period() -> None:
    scheduler = stepped_at(T0)
    assert scheduler.early_wait_s(T0 + 1 * MS, HZ, pose_waits=True) == pytest.approx(0.014)
    assert scheduler.early_wait_s(T0 + 15 * MS, HZ, pose_waits=True) == 0.0
    assert scheduler.early_wait_s(T0 + 30 * MS, HZ, pose_waits=True) == 0.0
    assert scheduler.early_wait_s(T0 + 1 * MS, HZ, pose_waits=False) is None
    # a clock that went back: at most one period
    assert scheduler.early_wait_s(T0 - 100 * MS, HZ, pose_waits=True) == pytest.approx(0.020)


def test_ticks_while_poses_flow_wait_one_and_a_half_periods() -> None:
    scheduler = stepped_at(T0)
    # the newest pose came 10 ms ago (< 1.5 periods = 30 ms): poses flow
    for since_ms, due in ((18, False), (29, False), (30, True)):
        now = T0 + since_ms * MS
        assert scheduler.due(now, HZ, tick=True, pose_waits=False,
                             newest_pose_ns=now - 10 * MS) is due, since_ms


def test_ticks_without_poses_step_after_nine_tenths_of_a_period() -> None:
    scheduler = stepped_at(T0)
    for since_ms, due in ((17, False), (18, True)):      # 0.9 * 20 ms = 18 ms
        now = T0 + since_ms * MS
        assert scheduler.due(now, HZ, tick=True, pose_waits=False,
                             newest_pose_ns=None) is due, since_ms
        # a pose that came 30 ms ago (1.5 periods) no longer flows
        assert scheduler.due(now, HZ, tick=True, pose_waits=False,
                             newest_pose_ns=now - 30 * MS) is due, since_ms


def test_dt_is_the_clock_time_since_the_last_step_capped() -> None:
    scheduler = stepped_at(T0)
    assert scheduler.begin_step(T0, HZ) is None                    # no time passed: no step
    assert scheduler.last_step_ns == T0
    assert scheduler.begin_step(T0 + 25 * MS, HZ) == pytest.approx(0.025)
    assert scheduler.last_step_ns == T0 + 25 * MS
    # at most max(0.1 s, 2 periods): 0.1 s at 50 Hz, 0.4 s at 5 Hz
    assert scheduler.begin_step(T0 + 2_000 * MS, HZ) == pytest.approx(0.1)
    assert scheduler.begin_step(T0 + 4_000 * MS, 5.0) == pytest.approx(0.4)


def steps_every(period_ns: int, count: int) -> StepScheduler:
    """A scheduler that counted `count` steps `period_ns` apart, the first at 0."""
    scheduler = StepScheduler()
    for k in range(count):
        scheduler.stepped(k * period_ns)
    return scheduler


def test_no_steps_no_rate() -> None:
    assert StepScheduler().rate(T0, HZ) == (0.0, False)


def test_rate_over_the_last_two_seconds_and_behind() -> None:
    # steps at 10 Hz from 0 to 3.0 s; at 3.0 s the window is (1.0 s, 3.0 s]: 20 steps
    scheduler = steps_every(100 * MS, 31)
    rate, behind = scheduler.rate(3_000 * MS, HZ)
    assert rate == pytest.approx(10.0)
    assert behind is True                                  # 10 Hz < 0.9 * 50 Hz
    assert scheduler.rate(3_000 * MS, 10.0) == (pytest.approx(10.0), False)
    # behind below 90 % of the sim rate: 10 Hz >= 0.9 * 11 Hz = 9.9 Hz, 10 Hz < 0.9 * 11.2 Hz
    assert scheduler.rate(3_000 * MS, 11.0)[1] is False
    assert scheduler.rate(3_000 * MS, 11.2)[1] is True


def test_not_behind_before_a_whole_window() -> None:
    # steps at 10 Hz from 0 to 1.0 s: the rate is over the 1 s since the first step
    scheduler = steps_every(100 * MS, 11)
    rate, behind = scheduler.rate(1_000 * MS, HZ)
    assert rate == pytest.approx(10.0) and behind is False
    # a clock that stopped (sim time paused) at the first step: no rate, not behind
    assert steps_every(100 * MS, 1).rate(0, HZ) == (0.0, False)


def test_restart_rate_forgets_the_steps() -> None:
    scheduler = steps_every(100 * MS, 31)
    scheduler.restart_rate()
    assert scheduler.rate(3_000 * MS, HZ) == (0.0, False)
