#!/usr/bin/env bash
# Creates .venv from PyPI (requirements-test.txt + this package, editable) unless it is up to
# date with the requirement files and setup.py. Needs only bash and Python 3.11 (see
# bootstrap-python.sh, which installs python3.11-venv on a fresh Debian 12 when run as root).
set -euo pipefail
cd "$(dirname "$0")/.."
stamp=.venv/.installed
if [ -f "$stamp" ] && [ "$stamp" -nt requirements.txt ] && [ "$stamp" -nt requirements-test.txt ] \
    && [ "$stamp" -nt setup.py ]; then
  exit 0
fi
py="$(scripts/bootstrap-python.sh)"
"$py" -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -r requirements-test.txt
.venv/bin/pip install -q --no-deps -e .
touch "$stamp"
