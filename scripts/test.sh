#!/usr/bin/env bash
# The README's second command (and CI's): set up .venv and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
exec .venv/bin/python -m pytest -q test "$@"
