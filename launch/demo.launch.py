"""
Launch ``detector_node`` on the installed demo bag, replayed on sim time.

``ros2 launch pedmtl_ros demo.launch.py [bag:=DIR] [rate:=1.0] [delay:=3.0]``

The bag plays with ``ros2 bag play --clock --loop`` where rosbag2 is installed, else with
``pedmtl play --clock --loop``, the package's own player. The node runs on the bag's clock.
"""

import os

from ament_index_python.packages import (get_package_prefix, get_package_share_directory,
                                         PackageNotFoundError)
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, ExecuteProcess, IncludeLaunchDescription,
                            OpaqueFunction)
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration


def player_command(bag, rate, delay, rosbag2):
    """
    Build the command that replays the bag.

    :param bag: the bag directory
    :param rate: the playback speed
    :param delay: seconds to wait before each pass (the node warms up meanwhile)
    :param rosbag2: whether ``ros2 bag`` is installed
    :returns: the command's words
    """
    if rosbag2:
        return ['ros2', 'bag', 'play', bag, '--clock', '40', '--loop', '--rate', rate,
                '--delay', delay]
    pedmtl = os.path.join(get_package_prefix('pedmtl_ros'), 'lib', 'pedmtl_ros', 'pedmtl')
    return [pedmtl, 'play', bag, '--clock', '--loop', '--rate', rate, '--delay', delay]


def _player(context):
    try:
        get_package_prefix('ros2bag')
        rosbag2 = True
    except PackageNotFoundError:
        rosbag2 = False
    words = [LaunchConfiguration(name).perform(context) for name in ('bag', 'rate', 'delay')]
    return [ExecuteProcess(cmd=player_command(*words, rosbag2), output='screen')]


def generate_launch_description():
    """
    Describe the launch: the node on sim time and the player.

    :returns: the ``LaunchDescription``
    """
    share = get_package_share_directory('pedmtl_ros')
    detector = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(os.path.join(share, 'launch', 'detector.launch.py')),
        launch_arguments={'use_sim_time': 'true'}.items())
    return LaunchDescription([
        DeclareLaunchArgument('bag', default_value=os.path.join(share, 'bags', 'pedmtl_demo'),
                              description='the bag directory'),
        DeclareLaunchArgument('rate', default_value='1.0', description='playback speed'),
        DeclareLaunchArgument('delay', default_value='3.0',
                              description='seconds before each pass'),
        detector,
        OpaqueFunction(function=_player),
    ])
