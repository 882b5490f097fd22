"""detector_node's parameters: descriptors, the params file, the README table, choices."""

import re

from pedmtl_ros.errors import ConfigError
from pedmtl_ros.ros.parameters import (check_choices, descriptor, PARAMETERS,
                                       RUNTIME_PARAMETERS)
import pytest
from rcl_interfaces.msg import ParameterType
from ros_harness import REPO
import yaml


def _defaults():
    return {name: default for name, (default, _, _) in PARAMETERS.items()}


def test_detector_yaml_matches_declared_defaults():
    data = yaml.safe_load((REPO / 'config' / 'detector.yaml').read_text())
    assert data['/**']['ros__parameters'] == _defaults()


def test_readme_parameter_table_matches_declared():
    text = (REPO / 'README.md').read_text()
    table = text[text.index('### Parameters'):text.index('### `/pedestrians/intent`')]
    rows = re.findall(r'^\| `(\w+)` \| `([^`]*)` \| ([^|]*) \| ([^|]*) \|$', table, re.M)
    assert [r[0] for r in rows] == list(PARAMETERS)
    for name, default, limits, description in rows:
        want, text_of_description, want_limits = PARAMETERS[name]
        assert description.strip() == text_of_description
        shown = yaml.safe_load(default)
        if isinstance(want, float):
            assert shown == pytest.approx(want, rel=1e-5), name
        else:
            assert shown == want and type(shown) is type(want), name
        if isinstance(want_limits, tuple) and isinstance(want_limits[0], str):
            assert limits.strip() == ', '.join(want_limits), name
        elif want_limits:
            low, high = (float(v) for v in limits.split('..'))
            assert (low, high) == want_limits, name
        else:
            assert not limits.strip(), name


def test_readme_runtime_knobs_match_declared():
    text = (REPO / 'README.md').read_text()
    line = text[text.index('Runtime knobs: '):]
    listed = re.findall(r'`(\w+)`', line[:line.index('. ')])
    assert listed and set(listed) == RUNTIME_PARAMETERS <= set(PARAMETERS)


def test_descriptor_carries_type_range_choices_and_read_only():
    knob = descriptor('conf_threshold', 0.25, 'minimum', (0.0, 1.0))
    assert knob.type == ParameterType.PARAMETER_DOUBLE and not knob.read_only
    assert (knob.floating_point_range[0].from_value,
            knob.floating_point_range[0].to_value) == (0.0, 1.0)
    choice = descriptor('transport', 'auto', 'which', ('auto', 'raw'))
    assert choice.read_only and choice.additional_constraints == 'one of: auto, raw'
    assert choice.type == ParameterType.PARAMETER_STRING
    side = descriptor('max_image_side', 8192, 'side', (1, 65536))
    assert side.type == ParameterType.PARAMETER_INTEGER
    assert (side.integer_range[0].from_value, side.integer_range[0].to_value) == (1, 65536)
    assert descriptor('optimize', True, 'x', None).type == ParameterType.PARAMETER_BOOL


def test_descriptions_are_short():
    assert all(len(description) <= 100 for _, description, _ in PARAMETERS.values())


@pytest.mark.parametrize('name,value,valid', [
    ('transport', 'foo', 'auto, raw, compressed'),
    ('reliability', 'RELIABLE', 'best_effort, reliable'),
    ('device', 'tpu', 'cpu, cuda, cuda:N'),
    ('device', 'cuda:x', 'cpu, cuda, cuda:N'),
    ('device', 'cuda:N', 'cpu, cuda, cuda:N'),
    ('precision', 'fp16', 'fp32, bf16')])
def test_check_choices_refuses_an_unknown_value_in_one_line(name, value, valid):
    values = dict(_defaults(), **{name: value})
    with pytest.raises(ConfigError) as caught:
        check_choices(values)
    assert str(caught.value) == f'parameter {name}: {value!r} is not one of {valid}'


def test_check_choices_takes_every_valid_value():
    for values in ({}, {'transport': 'raw'}, {'transport': 'compressed'}, {'device': 'cuda'},
                   {'device': 'cuda:1'}, {'reliability': 'reliable'}, {'precision': 'bf16'}):
        check_choices(dict(_defaults(), **values))
