"""Fuzz the parameter paths: any value of any type for any parameter, and any bytes as a
parameter file, ends in the settings or in one clear `ParameterError` line, never in another
exception. The node's parser (`grass_sim.ros.params`) and the replay's (`grass_sim.apps.replay`)
both get the same values. Settings are only parsed here: no field is planted.
"""

from __future__ import annotations

import math

from hypothesis import given, HealthCheck, settings
from hypothesis import strategies as st
import pytest

from grass_sim.apps.replay import params_from_values
from grass_sim.errors import GrassSimError
from grass_sim.io.params_file import read_param_file
from grass_sim.ros import params

DEFAULTS = {p.name: p.default for p in params.all_params(['tank'])}
NAMES = sorted(DEFAULTS)

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-2**63, max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.sampled_from(['exact', 'auto', 'cpu', 'cuda:7', 'builtin:tank', '', ' ', 'map']))
values = st.one_of(scalars, st.lists(scalars, max_size=5),
                   st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1,
                            max_size=4))
changes = st.dictionaries(st.sampled_from(NAMES), values, min_size=1, max_size=4)


def _one_line(exc: BaseException) -> None:
    text = str(exc)
    assert text and '\n' not in text and 'Traceback' not in text, text


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(changes)
def test_node_settings_accept_or_refuse_in_one_line(change):
    candidate = dict(DEFAULTS, **change)
    try:
        result = params.settings_from_values(candidate)
    except GrassSimError as exc:
        _one_line(exc)
        return
    field = result.field
    assert all(math.isfinite(v) and v > 0 for v in field.size)
    assert result.map_resolution > 0 and result.frame_id.strip()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(changes)
def test_replay_parameters_accept_or_refuse_in_one_line(change):
    try:
        result = params_from_values(change, 'fuzz')
    except GrassSimError as exc:
        _one_line(exc)
        return
    assert result.sim_rate_hz > 0 and math.isfinite(result.sim_rate_hz)
    assert result.map_resolution > 0 and result.frame_id.strip()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.one_of(
    st.binary(max_size=200),
    st.text(max_size=200).map(str.encode),
    st.builds(lambda key, value: f'grass_sim:\n  ros__parameters:\n    {key}: {value}\n'.encode(),
              st.sampled_from(NAMES), st.sampled_from(
                  ['[', '{a: 1}', '.nan', '-.inf', '1e400', '"x"', '[1, [2]]', '~', 'yes']))))
def test_any_bytes_as_a_parameter_file_is_read_or_refused_in_one_line(tmp_path, data):
    path = tmp_path / 'fuzz.yaml'
    path.write_bytes(data)
    try:
        values = read_param_file(path)
        params_from_values(values, str(path))
    except GrassSimError as exc:
        _one_line(exc)


def test_the_fuzzed_parsers_do_refuse_bad_values():
    """Not blind: known bad values are refused by both parsers with the parameter's name."""
    with pytest.raises(GrassSimError, match='map.resolution'):
        params.settings_from_values(dict(DEFAULTS, **{'map.resolution': -1.0}))
    with pytest.raises(GrassSimError, match='sim_rate_hz'):
        params_from_values({'sim_rate_hz': float('nan')})


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from([n for n in NAMES if not n.startswith('vehicles')]),
                       values, min_size=1, max_size=3))
def test_node_and_replay_refuse_the_same_values_with_the_same_reason(change):
    """One parser: a value the node refuses the replay refuses with the same message, and a
    value the node accepts the replay accepts."""
    node_error = replay_error = None
    try:
        params.settings_from_values(dict(DEFAULTS, **change))
    except GrassSimError as exc:
        node_error = str(exc)
    try:
        params_from_values(dict(change, vehicles=['tank']), 'fuzz')
    except GrassSimError as exc:
        replay_error = str(exc)
    assert replay_error == node_error
