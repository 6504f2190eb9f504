"""The package's public names: each one is what its module defines, and importing the package
loads neither Warp nor rclpy."""

import subprocess
import sys

import grass_sim


def test_every_public_name_resolves_to_its_module_definition():
    import importlib

    for name in grass_sim.__all__:
        if name == '__version__':
            continue
        value = getattr(grass_sim, name)
        module = importlib.import_module(grass_sim._PUBLIC[name])
        assert value is getattr(module, name), name


def test_import_grass_sim_is_light():
    code = ('import sys, grass_sim; '
            'print(sorted(m for m in ("warp", "rclpy", "numpy") if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == '[]'


def test_unknown_attribute_is_an_attribute_error():
    try:
        grass_sim.NoSuchThing  # noqa: B018
    except AttributeError as exc:
        assert 'NoSuchThing' in str(exc)
    else:
        raise AssertionError('no AttributeError')
