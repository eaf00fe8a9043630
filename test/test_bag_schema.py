"""ros2msg schema text built from the installed .msg files (no ROS graph)."""

from __future__ import annotations

import re

import pytest

from dfls_ros.bag.schema import (
    DELIMITER,
    SchemaError,
    find_interface_file,
    message_definition,
    type_description_hash,
)

BENCH_TYPES = [
    'sensor_msgs/msg/JointState', 'std_msgs/msg/Float64', 'sensor_msgs/msg/FluidPressure',
    'geometry_msgs/msg/WrenchStamped', 'std_msgs/msg/Float64MultiArray',
    'trajectory_msgs/msg/JointTrajectory', 'rosgraph_msgs/msg/Clock',
]


def _msg(t: str) -> str:
    return find_interface_file(t).read_text()


def test_joint_state_text_is_root_then_dependencies_depth_first():
    text = message_definition('sensor_msgs/msg/JointState')
    expected = (_msg('sensor_msgs/msg/JointState')
                + f'\n{DELIMITER}\nMSG: std_msgs/Header\n' + _msg('std_msgs/msg/Header')
                + f'\n{DELIMITER}\nMSG: builtin_interfaces/Time\n'
                + _msg('builtin_interfaces/msg/Time'))
    assert text == expected
    assert len(DELIMITER) == 80 and set(DELIMITER) == {'='}


def test_each_dependency_once_and_same_package_names_resolved():
    text = message_definition('trajectory_msgs/msg/JointTrajectory')
    deps = re.findall(r'^MSG: (\S+)$', text, flags=re.M)
    assert deps == ['std_msgs/Header', 'builtin_interfaces/Time',
                    'trajectory_msgs/JointTrajectoryPoint', 'builtin_interfaces/Duration']
    wrench = re.findall(r'^MSG: (\S+)$', message_definition('geometry_msgs/msg/WrenchStamped'),
                        flags=re.M)
    assert wrench.count('geometry_msgs/Vector3') == 1   # force and torque share one definition


def test_rosbags_parses_every_bench_definition():
    from rosbags.typesys import get_types_from_msg
    for t in BENCH_TYPES:
        types = get_types_from_msg(message_definition(t), t)
        assert t in types, t


def _rclpy_type_hashes(types: list[str]) -> dict[str, str]:
    """The hash rclpy itself reports for each type: from the graph info of a publisher of it
    (rmw computes it from the type support compiled into the message library, not from the
    ``.json`` file ``type_description_hash`` reads)."""
    import importlib

    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('type_hash_probe', context=ctx)
        hashes = {}
        for i, t in enumerate(types):
            pkg, _, name = t.split('/')
            msg_type = getattr(importlib.import_module(f'{pkg}.msg'), name)
            topic = f'/type_hash_probe_{i}'
            node.create_publisher(msg_type, topic, 1)
            (info,) = node.get_publishers_info_by_topic(topic)
            hashes[t] = str(info.topic_type_hash)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
    return hashes


def test_type_hash_matches_rclpy(ros_domain):
    """Every bench type's hash equals the one rclpy reports (that is what a subscriber of a
    recorded topic compares); a different type's hash differs."""
    reported = _rclpy_type_hashes(BENCH_TYPES)
    for t in BENCH_TYPES:
        assert re.fullmatch(r'RIHS01_[0-9a-f]{64}', reported[t]), reported[t]
        assert type_description_hash(t) == reported[t], t
    assert len(set(reported.values())) == len(BENCH_TYPES)


def test_bad_type_names_raise():
    with pytest.raises(SchemaError, match='pkg/msg/Type'):
        message_definition('not a type')
    with pytest.raises(SchemaError, match='no .msg definition'):
        message_definition('no_such_pkg/msg/Nothing')
    assert type_description_hash('no_such_pkg/msg/Nothing') == ''
