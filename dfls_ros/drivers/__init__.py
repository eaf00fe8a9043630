"""Bench-side drivers: wire protocol, safety supervisor, emulated device, ROS 2 driver node.

``protocol`` and ``supervisor`` are pure Python (no rclpy); ``bench_device`` is a plain process
that runs the plant behind the supervisor; ``bench_driver`` is the ROS 2 lifecycle node.
See docs/bench_protocol.md.
"""
