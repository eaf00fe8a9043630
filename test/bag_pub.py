"""Test publisher process for the bag tests: publishes ``--count`` numbered messages.

Message ``i`` carries ``i`` in its first numeric field (see ``make_message``) so a test can check
counts, order and gaps.  Prints ``READY`` once the publisher exists, ``STARTED`` when it starts
publishing (after ``--wait-subs`` subscribers matched), ``PUBLISHED <n>`` when done; then waits
for reliable acknowledgements and stays alive for ``--linger`` s (latched topics need a live
publisher).  QoS presets follow config/bench_interface.yaml: sensor, command, latched.
"""

from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

QOS = {
    'sensor': QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE),
    'command': QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE),
    'latched': QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL),
    'reliable': QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE),
}
#: Simulated time of /clock message 0 (s); message i is SIM_T0_S + i * 10 ms.
SIM_T0_S = 1000


def make_message(type_name: str, i: int, stamp_ns: int):
    """Message number ``i`` of ``type_name`` (a bench interface type)."""
    from builtin_interfaces.msg import Duration, Time
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    stamp = Time(sec=sec, nanosec=nsec)
    if type_name == 'std_msgs/msg/Float64':
        from std_msgs.msg import Float64
        return Float64(data=float(i))
    if type_name == 'std_msgs/msg/Float64MultiArray':
        from std_msgs.msg import Float64MultiArray
        return Float64MultiArray(data=[float(i), 0.001 * i])
    if type_name == 'sensor_msgs/msg/JointState':
        from sensor_msgs.msg import JointState
        m = JointState(name=['throttle', 'fuel_injector'], position=[float(i), 0.5],
                       velocity=[0.0, 0.002], effort=[])
        m.header.stamp, m.header.frame_id = stamp, 'ecu'
        return m
    if type_name == 'sensor_msgs/msg/FluidPressure':
        from sensor_msgs.msg import FluidPressure
        m = FluidPressure(fluid_pressure=float(i), variance=0.0)
        m.header.stamp, m.header.frame_id = stamp, 'intake_manifold'
        return m
    if type_name == 'geometry_msgs/msg/WrenchStamped':
        from geometry_msgs.msg import WrenchStamped
        m = WrenchStamped()
        m.wrench.force.z = float(i)
        m.header.stamp, m.header.frame_id = stamp, 'force_meter'
        return m
    if type_name == 'trajectory_msgs/msg/JointTrajectory':
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
        m = JointTrajectory(joint_names=['thrust', 'lambda'], points=[
            JointTrajectoryPoint(positions=[float(i), 1.0],
                                 time_from_start=Duration(sec=0, nanosec=100_000_000 * k))
            for k in range(3)])
        m.header.stamp = stamp
        return m
    if type_name == 'rosgraph_msgs/msg/Clock':
        from rosgraph_msgs.msg import Clock
        return Clock(clock=Time(sec=SIM_T0_S + i // 100, nanosec=(i % 100) * 10_000_000))
    raise SystemExit(f'bag_pub: unsupported type {type_name}')


def first_value(msg) -> float:
    """The number ``i`` carried by a message from :func:`make_message` (rclpy or rosbags)."""
    if hasattr(msg, 'clock'):
        return (msg.clock.sec - SIM_T0_S) * 100 + msg.clock.nanosec // 10_000_000
    for path in ('data', 'position', 'fluid_pressure', 'wrench', 'points'):
        if hasattr(msg, path):
            v = getattr(msg, path)
            if path == 'wrench':
                return float(v.force.z)
            if path == 'points':
                return float(v[0].positions[0])
            return float(v[0]) if not isinstance(v, float) else float(v)
    raise ValueError(f'no value in {msg!r}')


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument('--topic', required=True)
    p.add_argument('--type', default='std_msgs/msg/Float64')
    p.add_argument('--qos', default='reliable', choices=sorted(QOS))
    p.add_argument('--rate', type=float, default=100.0, help='Hz; 0 = as fast as possible')
    p.add_argument('--count', type=int, default=100)
    p.add_argument('--wait-subs', type=int, default=1)
    p.add_argument('--timeout', type=float, default=30.0)
    p.add_argument('--linger', type=float, default=0.0)
    ns = p.parse_args()
    rclpy.init()
    node = rclpy.create_node('bag_pub_' + ns.topic.strip('/').replace('/', '_'))
    from dfls_ros.bag.reader import get_message_class
    cls = get_message_class(ns.type)
    pub = node.create_publisher(cls, ns.topic, QOS[ns.qos])
    print('READY', flush=True)
    deadline = time.monotonic() + ns.timeout
    while pub.get_subscription_count() < ns.wait_subs:
        if time.monotonic() > deadline:
            print('NO_SUBSCRIBER', flush=True)
            sys.exit(3)
        time.sleep(0.01)
    print('STARTED', flush=True)
    t0 = time.perf_counter()
    for i in range(ns.count):
        pub.publish(make_message(ns.type, i, time.time_ns()))
        if ns.rate > 0:
            delay = t0 + (i + 1) / ns.rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
    print(f'PUBLISHED {ns.count}', flush=True)
    if QOS[ns.qos].reliability == ReliabilityPolicy.RELIABLE:
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    print('ACKED', flush=True)
    end = time.monotonic() + ns.linger
    while time.monotonic() < end:
        time.sleep(0.05)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == '__main__':
    main()
