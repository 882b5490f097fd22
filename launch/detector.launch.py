"""
Launch ``detector_node``.

``ros2 launch pedmtl_ros detector.launch.py [namespace:=/front] [params_file:=FILE]
[checkpoint:=FILE] [transport:=auto|raw|compressed] [use_sim_time:=true]``

``checkpoint`` and ``transport`` override the params file only when given; the node's topics
are relative, so ``namespace`` moves them all (``/front/camera/image_raw`` in,
``/front/pedestrians/intent`` out), while diagnostics stay on ``/diagnostics``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

ARGUMENTS = {
    'namespace': ('', 'namespace of the node and its topics'),
    'params_file': (None, 'detector_node parameters (default: the installed detector.yaml)'),
    'checkpoint': ('', 'a safetensors checkpoint (default: the params file, then the shipped '
                       'weights)'),
    'transport': ('', 'auto, raw or compressed (default: the params file, auto)'),
    'use_sim_time': ('false', 'take time from /clock, as when a bag plays with --clock'),
}


def _node(context):
    def value(name):
        return LaunchConfiguration(name).perform(context)

    overrides = {name: value(name) for name in ('checkpoint', 'transport') if value(name)}
    overrides['use_sim_time'] = value('use_sim_time').lower() in ('true', '1', 'yes')
    return [Node(package='pedmtl_ros', executable='detector_node', name='detector_node',
                 namespace=value('namespace'), parameters=[value('params_file'), overrides],
                 output='screen', emulate_tty=True)]


def generate_launch_description():
    """
    Describe the launch: its arguments and the node.

    :returns: the ``LaunchDescription``
    """
    share = get_package_share_directory('pedmtl_ros')
    defaults = {'params_file': os.path.join(share, 'config', 'detector.yaml')}
    declared = [DeclareLaunchArgument(name, default_value=defaults.get(name, default),
                                      description=description)
                for name, (default, description) in ARGUMENTS.items()]
    return LaunchDescription(declared + [OpaqueFunction(function=_node)])
