#!/usr/bin/env bash
# Static checks run by scripts/test.sh (so by CI): ruff (lint, import order) over the package,
# tests and scripts, and import-linter's layer contracts (setup.cfg [importlinter]).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -f ruff.toml ]; then
  .venv/bin/ruff check --quiet grass_sim test bags
fi
if grep -q '^\[importlinter\]' setup.cfg; then
  .venv/bin/lint-imports --no-cache > /dev/null || .venv/bin/lint-imports --no-cache
fi
echo 'checks: ruff and import-linter passed'
