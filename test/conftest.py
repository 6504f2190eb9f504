"""Shared fixtures: `device`, every Warp device the core can run on here.

Tests of the core take `device` instead of writing `device='cpu'`, so on a machine with a GPU
they run on both; CI and the project's machines have only the CPU.
"""

import pytest
import warp as wp

wp.config.quiet = True
wp.init()

DEVICES = ['cpu'] + (['cuda'] if wp.is_cuda_available() else [])
"""The devices the core tests run on."""


@pytest.fixture(scope='session', params=DEVICES)
def device(request) -> str:
    """A Warp device name: 'cpu', and 'cuda' where a GPU is available."""
    return request.param


@pytest.fixture(autouse=True, scope='session')
def _tree_cache_dir(tmp_path_factory):
    """Point the OBB tree cache (`vehicle.tree_cache`) at a temporary directory, so that the
    suite never writes into the user's ~/.cache."""
    import os

    old = os.environ.get('GRASS_SIM_CACHE_DIR')
    os.environ['GRASS_SIM_CACHE_DIR'] = str(tmp_path_factory.mktemp('grass_sim_cache'))
    yield
    if old is None:
        os.environ.pop('GRASS_SIM_CACHE_DIR', None)
    else:
        os.environ['GRASS_SIM_CACHE_DIR'] = old
