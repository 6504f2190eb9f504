#!/usr/bin/env bash
# `pip install .` into a fresh, empty virtual environment (no requirement files, no editable
# install), then run what a user would: `grass-sim --help` and a short simulation. Proves that
# setup.py declares every runtime dependency. CI runs it after the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
py="$(scripts/bootstrap-python.sh)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
"$py" -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install -q --upgrade pip
"$tmp/venv/bin/pip" install -q "$PWD"
cd "$tmp"                       # away from the checkout: the installed package, not the source
"$tmp/venv/bin/grass-sim" --help > /dev/null
# Without the `mujoco` extra, the MuJoCo example says in one line how to get it.
if "$tmp/venv/bin/grass-sim" example mujoco-rover 2> "$tmp/example.err"; then
  echo "grass-sim example mujoco-rover ran without mujoco installed" >&2; exit 1
fi
grep -q "pip install 'grass_sim\[mujoco\]'" "$tmp/example.err" || { cat "$tmp/example.err" >&2; exit 1; }
"$tmp/venv/bin/python" - <<'PY'
from grass_sim.config import FieldConfig, SolverConfig, VehicleSpec
from grass_sim.core.control import VehiclePose
from grass_sim.core.simulation import Simulation

sim = Simulation(FieldConfig(size=(4.0, 4.0), blades_per_cell=64), [VehicleSpec()],
                 SolverConfig(precision=3), device='cpu')
for k in range(20):
    sim.step({'tank': VehiclePose.from_xy_yaw(-3.0 + 0.1 * k, 0.0, 0.0, speed=5.0)}, 0.02)
grid = sim.trampling_map()
assert grid.data.max() > 0, 'the installed package trampled nothing'
print(f'pip install smoke test: grass-sim --help and 20 steps ran; max flattened {grid.data.max()}')
PY
