"""Build script for the dfls_ros ament_python package (colcon build, or pip install -e .)."""

import os

from setuptools import find_packages, setup

package_name = 'dfls_ros'


def config_data_files(root: str = 'config') -> list[tuple[str, list[str]]]:
    """Every file under ``config/`` (recursively) -> ``share/dfls_ros/config/...``."""
    entries = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(('.', '__')))
        files = sorted(
            os.path.join(dirpath, f) for f in filenames if not f.startswith('.')
        )
        if files:
            entries.append((os.path.join('share', package_name, dirpath), files))
    return entries


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        *config_data_files(),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='dfls_ros maintainers',
    maintainer_email='dfls-ros@example.com',
    description='Emulation and AMPC of an engine-driven ducted fan lift test bench (ROS 2).',
    license='Apache-2.0',
    python_requires='>=3.11',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            # ROS 2 nodes (ros2 run dfls_ros <name>)
            'engine_sim = dfls_ros.nodes.engine_sim:main',
            'fan_sim = dfls_ros.nodes.fan_sim:main',
            'reference_profile = dfls_ros.nodes.reference_profile:main',
            'ampc_controller = dfls_ros.nodes.ampc_controller:main',
            'sim_clock = dfls_ros.nodes.sim_clock:main',
            'mcap_recorder = dfls_ros.bag.recorder:main',
            'bag_player = dfls_ros.bag.player:main',
            'bench_driver = dfls_ros.drivers.bench_driver:main',
            'bench_device = dfls_ros.drivers.bench_device:main',
            # command-line tools
            'dfls-bench = dfls_ros.launch:main',
            'dfls-conformance = dfls_ros.conformance.runner:main',
            'dfls-sim = dfls_ros.sim:main',
            'dfls-sweep = dfls_ros.sweep.cli:main',
            'dfls-train = dfls_ros.models.train:main',
            'dfls-analyze = dfls_ros.analysis.cli:main',
            'dfls-bag = dfls_ros.bag.tools:main',
            'dfls-plant = dfls_ros.plant.cli:main',
        ],
    },
)
