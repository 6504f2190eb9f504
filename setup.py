"""Packaging for grass_sim: an ament_python ROS 2 Jazzy package that pip can install too."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'grass_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/rviz', glob('rviz/*.rviz')),
        ('share/' + package_name + '/bags', ['bags/demo.mcap', 'bags/straight_tank.mcap']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='grass_sim developers',
    maintainer_email='grass-sim@example.com',
    description='Warp simulation of grass trampled by vehicles, with a ROS 2 node, '
                'trampling maps and MCAP recording.',
    license='Apache-2.0',
    tests_require=['pytest'],
    extras_require={'test': ['pytest', 'rosbags']},
    entry_points={
        'console_scripts': [
            'grass-sim = grass_sim.cli:main',
            'grass_node = grass_sim.ros.node:main',
        ],
    },
)
