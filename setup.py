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
    # What `pip install .` needs to run `grass-sim` and the node: the names of
    # requirements.txt with its lower bounds (the exact pins stay there, for the venv and CI);
    # test/test_packaging.py keeps the two lists in step.
    install_requires=[
        'setuptools',
        'ros-jazzy-rclpy[fastrtps]>=7.1.6',
        'ros-jazzy-common-interfaces>=5.3.6',
        'warp-lang>=1.19.0',
        'numpy>=1.26,<3',
        'trimesh>=5.2.4',
        'mcap>=1.6.0',
        'mcap-ros2-support>=0.6.0',
        'zstandard>=0.22',
        'PyYAML>=6.0',
        'matplotlib>=3.8',
        'tqdm>=4.66',
    ],
    python_requires='>=3.11',
    zip_safe=True,
    maintainer='grass_sim developers',
    maintainer_email='grass-sim@example.com',
    description='Warp simulation of grass trampled by vehicles, with a ROS 2 node, '
                'trampling maps and MCAP recording.',
    license='Apache-2.0',
    # `pip install grass_sim[mujoco]`: the MuJoCo rover of `grass-sim example mujoco-rover`
    # (requirements-test.txt pins the version CI tests with).
    extras_require={'test': ['pytest', 'hypothesis', 'rosbags', 'mujoco>=3.17.0'],
                    'mujoco': ['mujoco>=3.17.0']},
    entry_points={
        'console_scripts': [
            'grass-sim = grass_sim.apps.cli:main',
            'grass_node = grass_sim.ros.node:main',
        ],
    },
)
