#!/usr/bin/env bash
# The README's second command (and CI's): set up .venv and run the whole test suite.
# With no arguments it first runs the lint and layer checks and the `pip install .` smoke test
# (scripts/checks.sh, scripts/pip-install-smoke.sh); arguments go to pytest alone
# (`bash scripts/test.sh -k bag` runs just those tests). pytest runs last, so its summary
# closes the output.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/venv.sh
if [ "$#" -eq 0 ]; then
  scripts/checks.sh
  scripts/pip-install-smoke.sh
fi
exec .venv/bin/python -m pytest -q test "$@"
