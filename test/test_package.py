"""package.xml: every dependency is a key rosdep resolves for Jazzy on Ubuntu Noble."""

import os
from pathlib import Path
import xml.etree.ElementTree as ET

import pytest
from ros_harness import REPO
import yaml

# keys with no rosdep rule: each one made `rosdep install --from-paths src` fail
NOT_IN_ROSDEP = {'python3-mcap-pip', 'python3-safetensors-pip'}


def _dependencies():
    root = ET.parse(REPO / 'package.xml').getroot()
    return [(e.tag, e.text.strip()) for e in root if e.tag.endswith('depend')]


def test_package_xml_names_no_key_that_rosdep_lacks():
    keys = [key for _, key in _dependencies()]
    assert keys and not NOT_IN_ROSDEP & set(keys)
    assert len(keys) == len(set(keys))
    # the runtime's imports are declared: torch, numpy, cv2, rosbags, the message packages
    for key in ('python3-torch', 'python3-numpy', 'python3-opencv', 'python3-rosbags-pip',
                'rclpy', 'lifecycle_msgs', 'sensor_msgs', 'launch_ros'):
        assert key in keys, key


def _rosdistro():
    # a checkout of github.com/ros/rosdistro, named by ROSDISTRO_DIR
    root = os.environ.get('ROSDISTRO_DIR')
    if not root or not (Path(root) / 'jazzy' / 'distribution.yaml').is_file():
        pytest.skip('set ROSDISTRO_DIR to a ros/rosdistro checkout to check the keys')
    return Path(root)


def test_package_xml_keys_exist_in_rosdistro_for_jazzy_on_noble():
    root = _rosdistro()
    distribution = yaml.safe_load((root / 'jazzy' / 'distribution.yaml').read_text())
    packages = set()
    for name, repository in distribution['repositories'].items():
        release = repository.get('release') or {}
        packages.update(release.get('packages', [name]) if release else ())
    rules = {}
    for name in ('base.yaml', 'python.yaml'):
        rules.update(yaml.safe_load((root / 'rosdep' / name).read_text()))
    for _, key in _dependencies():
        if key in packages:
            continue
        assert key in rules, f'{key}: neither a Jazzy package nor a rosdep key'
        rule = rules[key]
        ubuntu = rule.get('ubuntu', rule.get('*')) if isinstance(rule, dict) else rule
        if isinstance(ubuntu, dict) and 'pip' not in ubuntu:
            ubuntu = ubuntu.get('noble', ubuntu.get('*'))
        assert ubuntu, f'{key}: no rule for Ubuntu Noble'
