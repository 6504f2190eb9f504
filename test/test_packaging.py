"""Packaging: `pip install .` must bring everything the package imports at run time.

`requirements.txt` pins the versions for the project's venv and CI; `setup.py` declares the
same distributions (with those versions as lower bounds) for a plain `pip install`. The
smoke test of a real install into a fresh venv is `.ci/run`'s `scripts/pip-install-smoke.sh`.
"""

from __future__ import annotations

import ast
from pathlib import Path
import re

REPO = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    """Normalised distribution name of a requirement line (PEP 503: case, '-', '_', '.')."""
    name = re.match(r'\s*([A-Za-z0-9][A-Za-z0-9._-]*)', requirement).group(1)
    return re.sub(r'[-_.]+', '-', name).lower()


def _lower_bound(requirement: str) -> str | None:
    m = re.search(r'(?:==|>=)\s*([0-9][^,;\s]*)', requirement)
    return m.group(1) if m else None


def requirements() -> dict[str, str]:
    """requirements.txt as {normalised name: requirement}, comments and options skipped."""
    lines = (REPO / 'requirements.txt').read_text().splitlines()
    reqs = [line.split('#', 1)[0].strip() for line in lines]
    return {_name(r): r for r in reqs if r and not r.startswith('-')}


def install_requires() -> dict[str, str]:
    """setup.py's install_requires, read from its syntax tree (setup.py is not run)."""
    tree = ast.parse((REPO / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'install_requires':
            return {_name(r): r for r in ast.literal_eval(node.value)}
    raise AssertionError('setup.py has no install_requires')


def test_install_requires_covers_every_runtime_requirement_with_its_lower_bound():
    pinned, declared = requirements(), install_requires()
    assert len(pinned) >= 10
    missing = sorted(set(pinned) - set(declared))
    assert not missing, f'setup.py install_requires lacks {missing}'
    for name, requirement in pinned.items():
        assert _lower_bound(declared[name]) == _lower_bound(requirement), (name, declared[name])
    extras = {_name(r): r for r in pinned.values() if '[' in r}
    for name, requirement in extras.items():
        assert requirement.split(']')[0] in declared[name], (name, declared[name])


def test_the_name_check_is_not_blind():
    assert _name('ros-jazzy-rclpy[fastrtps]==7.1.6') == 'ros-jazzy-rclpy'
    assert _name('PyYAML>=6.0') == 'pyyaml' and _name('mcap_ros2.support') == 'mcap-ros2-support'
    assert _lower_bound('numpy>=1.26,<3') == '1.26' and _lower_bound('tqdm') is None
