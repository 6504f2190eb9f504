"""`grass-sim bench`: timed scenarios, printed as a table or as one JSON object.

Each scenario is a function `(device, quick) -> list[dict]`; every dict carries at least
`name`, `blades`, `device`, `ms_per_step_median` and `ms_per_step_p99`. Other modules add
scenarios with `@scenario('name')`. Speed is measured here, never by timed assertions in tests.
"""

from __future__ import annotations

import json
import platform
import time
from typing import Callable

import numpy as np

from grass_sim.errors import ParameterError

SCENARIOS: dict[str, Callable[[str, bool], list[dict]]] = {}
"""Registered scenarios by name, in registration order."""
SCENARIO_MODULES: tuple[str, ...] = (
    'grass_sim.bench.default', 'grass_sim.bench.replay', 'grass_sim.bench.lod',
    'grass_sim.bench.recovery', 'grass_sim.bench.huge_field', 'grass_sim.bench.fleet',
    'grass_sim.bench.obb_build',
    'grass_sim.ros.bench', 'grass_sim.ros.bench_load')
"""Modules that register their scenarios when imported, in the order they run."""


SCENARIO_NEEDS: dict[str, tuple[str, ...]] = {}
"""Modules a scenario imports that a pure-simulation install may lack (rclpy), by name."""


def scenario(name: str, needs: tuple[str, ...] = ()):
    """Register a benchmark scenario function under `name`; `needs` names the modules it
    imports that may be missing (it is then skipped with the reason, not failed)."""
    def register(fn):
        SCENARIOS[name] = fn
        SCENARIO_NEEDS[name] = tuple(needs)
        return fn
    return register


def missing_module(name: str) -> str | None:
    """Why scenario `name` cannot run here (a module it needs does not import), or None."""
    import importlib

    for module in SCENARIO_NEEDS.get(name, ()):
        try:
            importlib.import_module(module)
        except ImportError as exc:
            return f'needs {module}, which does not import here ({exc})'
    return None


def summarize(name: str, blades: int, device: str, step_ms: list[float], **extra) -> dict:
    """One scenario's result row from per-step wall times [ms]."""
    t = np.asarray(step_ms, dtype=np.float64)
    row = {'name': name, 'blades': int(blades), 'device': device,
           'ms_per_step_median': round(float(np.median(t)), 3),
           'ms_per_step_p99': round(float(np.percentile(t, 99)), 3),
           'steps': int(t.size)}
    row.update(extra)
    return row


def run(names: list[str] | None, device: str, *, quick: bool = False,
        note: Callable[[str], None] | None = None,
        progress: Callable[[str], None] | None = None) -> dict:
    """Run the named scenarios (all by default).

    A scenario whose modules do not import (`scenario(needs=...)`: rclpy on a machine without
    ROS) is skipped: `note` (default: print to stderr) gets one line, and the result lists it.
    `progress`, if given, gets a line as each scenario starts and one as it ends, with its wall
    time (a whole bench takes about 15 min on a 2-core CPU, `paper_table1` alone about 10).

    Returns:
        {'scenarios': [rows], 'skipped': [{'name', 'reason'}], 'machine': {...}, 'date': ...}
    """
    import importlib
    import sys

    for module in SCENARIO_MODULES:
        importlib.import_module(module)
    unknown = [name for name in names or [] if name not in SCENARIOS]
    if unknown:
        raise ParameterError(f'unknown scenario {unknown[0]!r}; known: {", ".join(SCENARIOS)}')
    note = note or (lambda line: print(line, file=sys.stderr))
    rows, skipped = [], []
    todo = names or list(SCENARIOS)
    for i, name in enumerate(todo, 1):
        reason = missing_module(name)
        if reason is not None:
            note(f'grass-sim bench: skipping {name}: {reason}')
            skipped.append({'name': name, 'reason': reason})
            continue
        if progress is not None:
            progress(f'grass-sim bench: [{i}/{len(todo)}] {name} ...')
        start = time.perf_counter()
        rows.extend(SCENARIOS[name](device, quick))
        if progress is not None:
            progress(f'grass-sim bench: [{i}/{len(todo)}] {name} done in '
                     f'{time.perf_counter() - start:.1f} s')
    return {'scenarios': rows, 'skipped': skipped, 'machine': machine_info(),
            'date': time.strftime('%Y-%m-%d', time.gmtime())}


def machine_info() -> dict:
    """Processor, core count and Python of this machine."""
    import os
    cpu = platform.processor() or platform.machine()
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    return {'cpu': cpu, 'cores': os.cpu_count(), 'python': platform.python_version()}


def format_table(result: dict) -> str:
    """The result as an aligned text table."""
    head = f"{'scenario':<40} {'device':<8} {'blades':>10} {'median ms':>10} {'p99 ms':>9}"
    lines = [head, '-' * len(head)]
    for r in result['scenarios']:
        lines.append(f"{r['name']:<40} {r['device']:<8} {r['blades']:>10,} "
                     f"{r['ms_per_step_median']:>10.3f} {r['ms_per_step_p99']:>9.3f}")
    m = result['machine']
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, "
                 f"{result['date']}")
    return '\n'.join(lines)


def dumps(result: dict) -> str:
    """The result as one JSON object."""
    return json.dumps(result)
