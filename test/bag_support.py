"""Shared helper for the tests that build bags: the `bags/make_bags.py` script as a module."""

import importlib.util
from pathlib import Path

MAKE_BAGS = Path(__file__).resolve().parent.parent / 'bags' / 'make_bags.py'


def load_make_bags():
    """Import `bags/make_bags.py` (a script, not a package module) and return it."""
    spec = importlib.util.spec_from_file_location('make_bags', MAKE_BAGS)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
