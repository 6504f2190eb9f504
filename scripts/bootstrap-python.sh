#!/usr/bin/env bash
# Makes sure a Python 3.11 that can create virtual environments exists (fresh Debian 12 ships
# python3.11 without venv/ensurepip). Prints the interpreter to use.
set -euo pipefail
py="${PYTHON:-python3.11}"
if ! command -v "$py" >/dev/null 2>&1; then
  py=python3
fi
if ! "$py" -c 'import sys, venv, ensurepip; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "installing python3.11-venv from Debian's packages" >&2
    apt-get update -qq >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3.11 python3.11-venv >&2
    py=python3.11
  else
    echo "grass_sim needs Python 3.11 with venv (Debian: apt-get install python3.11-venv)" >&2
    exit 1
  fi
fi
command -v "$py"
