"""The launch files: their node, arguments and player, with launch stand-ins or the real one."""

import ast
import importlib.util
import sys
import types

import pytest
from ros_harness import INSTALL, REPO

LAUNCH = REPO / 'launch'


def _calls(path, name):
    # every call of NAME(...) in a launch file: its literal positional and keyword arguments
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == name:
            args = [a.value for a in node.args if isinstance(a, ast.Constant)]
            kwargs = {k.arg: k.value.value for k in node.keywords
                      if isinstance(k.value, ast.Constant)}
            found.append((args, kwargs))
    return found


def _arguments(path):
    # the detector launch declares its arguments from its ARGUMENTS dict
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and node.targets[0].id == 'ARGUMENTS':
            return list(ast.literal_eval(node.value))
    return [args[0] for args, _ in _calls(path, 'DeclareLaunchArgument')]


def test_launch_detector_starts_the_installed_node_with_its_arguments():
    (args, kwargs), = _calls(LAUNCH / 'detector.launch.py', 'Node')
    assert (kwargs['package'], kwargs['executable']) == ('pedmtl_ros', 'detector_node')
    assert (INSTALL / 'lib' / 'pedmtl_ros' / 'detector_node').is_file()
    assert _arguments(LAUNCH / 'detector.launch.py') == [
        'namespace', 'params_file', 'checkpoint', 'transport', 'use_sim_time']
    assert _arguments(LAUNCH / 'demo.launch.py') == ['bag', 'rate', 'delay']


def test_launch_files_are_installed_as_they_are_in_the_source():
    for path in LAUNCH.glob('*.launch.py'):
        installed = INSTALL / 'share' / 'pedmtl_ros' / 'launch' / path.name
        assert installed.read_bytes() == path.read_bytes(), f'{installed} is stale: make install'


def test_readme_shows_the_launch_files_and_their_arguments():
    text = (REPO / 'README.md').read_text()
    assert 'ros2 launch pedmtl_ros detector.launch.py' in text
    assert 'ros2 launch pedmtl_ros demo.launch.py' in text
    for name in _arguments(LAUNCH / 'detector.launch.py'):
        assert f'{name}:=' in text, name


class _Recorder:
    """A stand-in for a launch action or substitution that keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _load_with_stubs(monkeypatch, path, share, values, packages):
    # the launch file imported against stand-ins of launch, launch_ros and the ament index
    class Configuration(_Recorder):
        def perform(self, context):
            return values[self.args[0]]

    class PackageNotFoundError(KeyError):
        pass

    def prefix(name):
        if name not in packages:
            raise PackageNotFoundError(name)
        return f'/opt/{name}'

    stubs = {
        'launch': {'LaunchDescription': _Recorder},
        'launch.actions': {'DeclareLaunchArgument': _Recorder, 'OpaqueFunction': _Recorder,
                           'ExecuteProcess': _Recorder, 'IncludeLaunchDescription': _Recorder},
        'launch.substitutions': {'LaunchConfiguration': Configuration},
        'launch.launch_description_sources': {'PythonLaunchDescriptionSource': _Recorder},
        'launch_ros.actions': {'Node': _Recorder},
        'ament_index_python.packages': {
            'get_package_share_directory': lambda name: share, 'get_package_prefix': prefix,
            'PackageNotFoundError': PackageNotFoundError}}
    for name, attributes in stubs.items():
        monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**attributes))
    spec = importlib.util.spec_from_file_location(path.stem.replace('.', '_'), path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _opaque(description):
    entities = description.args[0]
    return next(e for e in entities if isinstance(e, _Recorder) and 'function' in e.kwargs)


@pytest.mark.parametrize('given,overrides', [
    ({}, {'use_sim_time': False}),
    ({'checkpoint': '/ck.safetensors', 'transport': 'raw', 'use_sim_time': 'true'},
     {'checkpoint': '/ck.safetensors', 'transport': 'raw', 'use_sim_time': True})])
def test_launch_detector_overrides_the_params_file_only_with_what_is_given(
        monkeypatch, given, overrides):
    values = {'namespace': '/front', 'params_file': '/share/config/detector.yaml',
              'checkpoint': '', 'transport': '', 'use_sim_time': 'false'}
    values.update(given)
    module = _load_with_stubs(monkeypatch, LAUNCH / 'detector.launch.py', '/share', values, ())
    description = module.generate_launch_description()
    declared = {e.args[0]: e.kwargs['default_value'] for e in description.args[0]
                if 'default_value' in e.kwargs}
    assert declared['params_file'] == '/share/config/detector.yaml'
    assert declared['transport'] == '' and declared['use_sim_time'] == 'false'
    (node,) = _opaque(description).kwargs['function'](None)
    assert node.kwargs['namespace'] == '/front'
    assert node.kwargs['parameters'] == ['/share/config/detector.yaml', overrides]


@pytest.mark.parametrize('packages,command', [
    (('ros2bag', 'pedmtl_ros'), ['ros2', 'bag', 'play', '/bag', '--clock', '40', '--loop',
                                 '--rate', '2.0', '--delay', '3.0']),
    (('pedmtl_ros',), ['/opt/pedmtl_ros/lib/pedmtl_ros/pedmtl', 'play', '/bag', '--clock',
                       '--loop', '--rate', '2.0', '--delay', '3.0'])])
def test_launch_demo_plays_with_ros2_bag_where_installed_else_pedmtl_play(
        monkeypatch, packages, command):
    values = {'bag': '/bag', 'rate': '2.0', 'delay': '3.0'}
    module = _load_with_stubs(monkeypatch, LAUNCH / 'demo.launch.py', '/share', values,
                              packages)
    description = module.generate_launch_description()
    bag = next(e for e in description.args[0] if e.args and e.args[0] == 'bag')
    assert bag.kwargs['default_value'] == '/share/bags/pedmtl_demo'
    include = next(e for e in description.args[0] if 'launch_arguments' in e.kwargs)
    assert dict(include.kwargs['launch_arguments']) == {'use_sim_time': 'true'}
    (player,) = _opaque(description).kwargs['function'](None)
    assert player.kwargs['cmd'] == command


def test_launch_detector_runs_under_real_launch_ros():
    pytest.importorskip('launch_ros')
    from launch import LaunchContext
    from launch.actions import DeclareLaunchArgument
    spec = importlib.util.spec_from_file_location('detector_launch',
                                                  LAUNCH / 'detector.launch.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    names = [e.name for e in description.entities if isinstance(e, DeclareLaunchArgument)]
    assert names == list(module.ARGUMENTS)
    context = LaunchContext()
    for entity in description.entities:
        entity.visit(context)
    (node,) = description.entities[-1].execute(context)
    assert node.node_package == 'pedmtl_ros' and node.node_executable == 'detector_node'
