#!/usr/bin/env bash
# The GPU machine's side of a run (see DEVELOPERS.md, "The GPU machine"): unpack Warp, install
# the carried wheels, name the card, compare CPU against CUDA (COMPARE=1), bench scenarios
# (SCEN="default replay_demo ...", STO seconds each), then EXTRA. Run from the repository root.
set -uo pipefail
mkdir -p /tmp/warp-parts
cp .device/warp/p1/part.* /tmp/warp-parts/ 2>/dev/null
if [ ! -d /tmp/warp ]; then cat /tmp/warp-parts/part.* | xz -dc -T0 | tar xf - -C /tmp; fi
pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl 2>&1 | tail -2
export PYTHONPATH=/tmp:/tmp/site:$PWD
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
lscpu | grep 'Model name' | tee -a "$OUT/gpu.txt"
if [ -n "${COMPARE:-}" ]; then
  timeout "${CTO:-150}" python3 scripts/gpu/compare.py > "$OUT/compare.out" 2> "$OUT/compare.err"
  echo "compare rc=$?"; tail -c 2500 "$OUT/compare.out"
fi
for s in ${SCEN:-}; do
  timeout "${STO:-200}" python3 -m grass_sim.apps.cli bench --device cuda --scenario "$s" --json \
    > "$OUT/bench_cuda_$s.json" 2> "$OUT/bench_cuda_$s.err"
  echo "$s rc=$?"; tail -c 700 "$OUT/bench_cuda_$s.json"
done
if [ -n "${EXTRA:-}" ]; then bash -c "$EXTRA"; fi
