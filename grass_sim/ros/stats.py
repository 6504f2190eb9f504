# SPDX-License-Identifier: Apache-2.0
"""The node's counters and the stats JSON object built from them (no rclpy).

`node_stats` returns what `GrassSimNode.stats()` reports and `~/stats` publishes: counters
since the start, timings over the last STATS_WINDOW steps [ms].
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
import time
from typing import Any

import numpy as np

STATS_WINDOW = 500
"""Steps (and poses) the timing statistics are taken over: 10 s at 50 Hz."""


LATENCY_LOG_LIMIT = 1_000_000
"""Most (pose stamp, map stamp) pairs `NodeCounters.map_followed` adds to a latency log."""


def _window() -> collections.deque:
    return collections.deque(maxlen=STATS_WINDOW)


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if len(values) else 0.0


def _p99(values: np.ndarray) -> float:
    return float(np.percentile(values, 99)) if len(values) else 0.0


def _max(values: np.ndarray) -> float:
    return float(np.max(values)) if len(values) else 0.0


@dataclass
class NodeCounters:
    """What the node counts and times for its stats."""

    steps: int = 0
    """Steps since the start."""
    resets: int = 0
    """Resets of the grass (backward clock jumps) since the start."""
    maps_published: int = 0
    """Trampling maps published since the start."""
    slow_maps_published: int = 0
    """Pairs of damage and track age maps published since the start."""
    markers_published: int = 0
    """MarkerArrays published since the start."""
    marker_ms: float = 0.0
    """Time the last MarkerArray took to build, encode and publish [ms]."""
    marker_points: int = 0
    """Points in the last MarkerArray."""
    record_errors: int = 0
    """Recording calls that raised (the recording counts its own write errors)."""
    last_report: Any = None
    """The `StepReport` of the last step, None before the first."""
    step_times: collections.deque = field(default_factory=_window)
    """Duration of the last steps [ms]."""
    latencies: collections.deque = field(default_factory=_window)
    """Wall time from a pose's arrival to the publication of the map it changed [ms]."""

    def stepped(self, report: Any) -> None:
        """Count one step and its `StepReport` (`step_ms` [ms])."""
        self.steps += 1
        self.step_times.append(report.step_ms)
        self.last_report = report

    def map_followed(self, arrivals: list[tuple[float, int]], map_stamp_ns: int,
                     log: list[tuple[int, int]] | None) -> None:
        """A map stamped `map_stamp_ns` [ns] was published after a step that used the poses
        `arrivals` ((monotonic arrival time [s], header stamp [ns]) each): count their
        latencies [ms] up to now, and add (pose stamp, map stamp) to `log` unless None or
        full (LATENCY_LOG_LIMIT)."""
        done = time.monotonic()
        self.latencies.extend((done - a) * 1e3 for a, _ in arrivals)
        if log is not None and len(log) < LATENCY_LOG_LIMIT:
            log.extend((stamp, map_stamp_ns) for _, stamp in arrivals)


def node_stats(counters: NodeCounters, *, stamp_ns: int, device: str, precision: str,
               step_rate_hz: float, behind: bool, worker_errors: int, repaired_patches: int,
               vehicles: dict[str, dict], lod: bool, recorded: dict[str, int] | None,
               record_errors: int) -> dict[str, Any]:
    """The stats object (JSON-ready) of the node.

    Args:
        counters: The node's counters and timing windows.
        stamp_ns: Node-clock time of the report [ns].
        device: Warp device of the simulation.
        precision: Name of the solver's precision.
        step_rate_hz: Achieved steps per second of node clock [Hz].
        behind: Whether that rate is short of the sim rate (`StepScheduler.rate`).
        worker_errors: Errors raised in the worker threads since the start.
        repaired_patches: Patches the guard repaired since the start.
        vehicles: Per-vehicle input counters (`PoseGate.report()`).
        lod: Whether the simulation runs levels of detail.
        recorded: Messages recorded per kind, None when not recording.
        record_errors: Recording errors since the start, all of them.
    """
    times, latencies = np.array(counters.step_times), np.array(counters.latencies)
    report = counters.last_report
    return {
        'stamp_ns': stamp_ns,
        'device': device,
        'precision': precision,
        'steps': counters.steps,
        'step_rate_hz': round(step_rate_hz, 2),
        'behind': behind,
        'worker_errors': worker_errors,
        'step_ms': report.step_ms if report else 0.0,
        'step_ms_mean': _mean(times),
        'step_ms_p99': _p99(times),
        'step_ms_max': _max(times),
        'active_blades': report.active_blades if report else 0,
        'resets': counters.resets,
        'repaired_patches': repaired_patches,
        'maps_published': counters.maps_published,
        'slow_maps_published': counters.slow_maps_published,
        'markers_published': counters.markers_published,
        'marker_ms': counters.marker_ms,
        'marker_points': counters.marker_points,
        'pose_to_map_ms_mean': _mean(latencies),
        'pose_to_map_ms_p99': _p99(latencies),
        'pose_to_map_ms_max': _max(latencies),
        'vehicles': vehicles,
        'lod': lod,
        'recorded': recorded,
        'record_errors': record_errors,
    }
