"""Slow time: the node's `recovery.time_scale` and the replay's `--recover-for / --snapshots`.

* `scaled_step` is the one rule the node (and the replay of a node's parameters) steps by:
  while a vehicle drives, a step covers dt of clock time, as always (contacts, passes and the
  elastic spring-back are physics of seconds); while none drives (idle: no vehicle pose
  accepted within `POSE_TIMEOUT_S` of clock, or no vehicle at all), a step covers
  dt x `recovery.time_scale` of simulated time: the step itself takes min(1, scale) x dt with
  the vehicles where they stand, and a scale above 1 adds `Simulation.advance((scale - 1) dt)`
  (re-erection and regrowth in closed form). At a scale of 1 nothing changes. At the
  simulation's longest simulated time (`Simulation.time_left`, `core.state.MAX_SIM_TIME_S`)
  it logs a warning once and stops fast-forwarding (and stepping): the node runs on.
* `parse_duration` / `format_duration`: '30min', '1h', '48h', '2d', '90s' or plain seconds.
* `snapshot_times`: the times after the end of a replay at which `grass-sim replay` writes
  the maps (`--recover-for`, `--snapshots`).

No rclpy; times in seconds unless a name says otherwise.
"""

from __future__ import annotations

import logging
import math
import re
from typing import Any, Mapping, Sequence
import weakref

from grass_sim.errors import ParameterError

log = logging.getLogger(__name__)

__all__ = ['format_duration', 'is_idle', 'parse_duration', 'scaled_step', 'snapshot_times']

_UNITS = {'s': 1.0, 'sec': 1.0, 'min': 60.0, 'm': 60.0, 'h': 3600.0, 'd': 86400.0}
"""Duration units [s]: seconds, minutes (`min`, `m`), hours, days."""

_DURATION_RE = re.compile(r'^\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([a-z]*)\s*$')


def parse_duration(text: Any, what: str = 'duration') -> float:
    """Seconds of a duration: '30min', '1h', '48h', '2d', '90s', '1.5h' or a plain number of
    seconds ('3600', or an int / float).

    Raises:
        ParameterError: not a finite duration >= 0 with one of the units s, min, h, d (one
            line naming `what`).
    """
    if isinstance(text, bool):
        raise ParameterError(f'{what} must be a duration like 30min, 1h, 2d or seconds, '
                             f'got {text!r}')
    if isinstance(text, (int, float)):
        seconds = float(text)
    else:
        match = _DURATION_RE.match(str(text).lower())
        if match is None or match.group(2) not in ('', *_UNITS):
            raise ParameterError(f'{what} must be a duration like 30min, 1h, 2d or seconds '
                                 f'(units s, min, h, d), got {text!r}')
        seconds = float(match.group(1)) * _UNITS.get(match.group(2), 1.0)
    if not math.isfinite(seconds) or seconds < 0.0:
        raise ParameterError(f'{what} must be a finite duration >= 0, got {text!r}')
    return seconds


def format_duration(seconds: float) -> str:
    """A short name of a duration for file names and titles: the largest of d, h, min, s that
    divides it whole ('2d', '12h', '30min', '90s'), else seconds ('1.5s')."""
    for unit, size in (('d', 86400.0), ('h', 3600.0), ('min', 60.0)):
        count = seconds / size
        if count >= 1.0 and abs(count - round(count)) < 1e-9:
            return f'{int(round(count))}{unit}'
    if abs(seconds - round(seconds)) < 1e-9:
        return f'{int(round(seconds))}s'
    return f'{seconds:g}s'


def _label(text: Any, seconds: float) -> str:
    """The name of a snapshot: the duration as written ('48h', '30min'), or
    `format_duration` of plain seconds."""
    if isinstance(text, str) and _DURATION_RE.match(text.lower()).group(2):   # parsed before
        return re.sub(r'\s+', '', text.lower())
    return format_duration(seconds)


def snapshot_times(recover_for: Any = None, snapshots: Any = None) -> list[tuple[float, str]]:
    """The times after the end of a replay at which the maps are written: (seconds, name),
    ascending, the name as written ('48h' stays '48h'; plain seconds get `format_duration`).

    Args:
        recover_for: How long the grass recovers after the replay (`--recover-for`); None:
            until the last snapshot.
        snapshots: Comma-separated durations ('1h,12h,48h') or a sequence of them; None: one
            snapshot at `recover_for`.

    Returns:
        [] when both are None; otherwise the snapshots, always ending at recover_for.

    Raises:
        ParameterError: a bad duration, a snapshot at 0 or beyond `recover_for`, or a
            `recover_for` beyond `core.state.MAX_SIM_TIME_S` (one line).
    """
    if recover_for is None and snapshots is None:
        return []
    total = None if recover_for is None else parse_duration(recover_for, '--recover-for')
    named: dict[float, str] = {}
    if snapshots is not None:
        items = snapshots.split(',') if isinstance(snapshots, str) else list(snapshots)
        if not [i for i in items if str(i).strip()]:
            raise ParameterError(f'--snapshots must list durations like 1h,12h,48h, got '
                                 f'{snapshots!r}')
        for item in items:
            if isinstance(item, str) and not item.strip():
                raise ParameterError(f'--snapshots has an empty entry: {snapshots!r}')
            t = parse_duration(item, '--snapshots')
            if t <= 0.0:
                raise ParameterError(f'--snapshots must be after the end of the replay '
                                     f'(> 0), got {item!r}')
            named.setdefault(t, _label(item, t))
    if total is None:
        total = max(named)
    elif total <= 0.0:
        raise ParameterError(f'--recover-for must be > 0, got {recover_for!r}')
    from grass_sim.core.state import MAX_SIM_TIME_S  # lazily: no kernels here
    if total > MAX_SIM_TIME_S:
        what, got = ('--recover-for', recover_for) if recover_for is not None \
            else ('--snapshots', format_duration(total))
        raise ParameterError(f'{what} must be at most {MAX_SIM_TIME_S:g} s (the longest '
                             f'simulated time), got {got!r}')
    beyond = [named[t] for t in sorted(named) if t > total]
    if beyond:
        raise ParameterError(f'--snapshots {beyond[0]} is beyond --recover-for '
                             f'{_label(recover_for, total)}')
    named.setdefault(total, _label(recover_for, total))
    return sorted(named.items())


def is_idle(last_pose_ns: int | None, now_ns: int, pose_timeout_s: float) -> bool:
    """Whether no vehicle drives at `now_ns` [ns]: no pose accepted yet (`last_pose_ns` None)
    or the newest one more than `pose_timeout_s` [s] before now."""
    return last_pose_ns is None or now_ns - last_pose_ns > pose_timeout_s * 1e9


def scaled_step(sim: Any, poses: Mapping[str, Any] | Sequence, dt: float, time_scale: float,
                idle: bool, *, wait: bool = True) -> Any:
    """One step of `dt` [s] of clock time under `recovery.time_scale` (module docstring).

    Args:
        sim: The `Simulation`.
        poses: The vehicles' poses for the step (`Simulation.step`).
        dt: Clock time the step covers [s].
        time_scale: Simulated seconds per clock second while idle (> 0).
        idle: Whether no vehicle drives (`is_idle`).
        wait: Passed to `Simulation.step` (an advance always waits).

    Returns:
        The `StepReport` of the vehicle step (its `step_ms` including the advance); an empty
        one where the simulated time is at its maximum (warned once per simulation).
    """
    if not idle or time_scale == 1.0:
        step_s, extra_s = dt, 0.0
    else:
        step_s, extra_s = dt * min(1.0, time_scale), dt * max(0.0, time_scale - 1.0)
    if step_s > sim.time_left():
        _warn_at_bound(sim)
        from grass_sim.core.simulation import StepReport  # lazily: no kernels here
        return StepReport(0.0, 0, 0)
    report = sim.step(poses, step_s, wait=wait)
    if extra_s > 0.0:
        left = sim.time_left()
        if extra_s >= left:
            _warn_at_bound(sim)
            extra_s = left
        if extra_s > 0.0:
            try:
                report.step_ms += sim.advance(extra_s).step_ms
            except ParameterError:          # the bound, to the last bit of rounding
                pass
    return report


_WARNED: 'weakref.WeakSet[Any]' = weakref.WeakSet()
"""The simulations `scaled_step` warned of reaching the longest simulated time."""


def _warn_at_bound(sim: Any) -> None:
    """Warn (once per simulation) that the simulated time reached its maximum."""
    if sim in _WARNED:
        return
    _WARNED.add(sim)
    log.warning('simulated time %.6g s is at its maximum (%.6g s left): '
                'recovery.time_scale stops fast-forwarding and the grass stops at this time',
                sim.time, sim.time_left())
