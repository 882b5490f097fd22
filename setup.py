"""Setup script for the pedmtl_ros ament_python package."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'pedmtl_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['weights/*.safetensors']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*'))),
        ('share/' + PACKAGE + '/launch', sorted(glob('launch/*.launch.py'))),
        ('share/' + PACKAGE + '/bags/pedmtl_demo', sorted(glob('bags/pedmtl_demo/*'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='pedmtl_ros maintainers',
    maintainer_email='maintainers@pedmtl-ros.invalid',
    description='Single-shot multitask pedestrian detection and intention prediction.',
    license='MIT',
    entry_points={
        'console_scripts': [
            'detector_node = pedmtl_ros.ros.detector_node:main',
            'pedmtl = pedmtl_ros.cli:main',
        ],
    },
)
