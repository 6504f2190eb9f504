#!/usr/bin/env bash
# The README's first command: set up .venv and run the demo (replay of bags/demo.mcap on CPU).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
exec .venv/bin/grass-sim demo "$@"
