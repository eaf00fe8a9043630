"""``python -m dfls_ros.nodes.container``: the simulated graph composed in one process.

The same node classes as the separate processes (engine_sim, fan_sim, reference_profile,
ampc_controller and, with ``--sim-clock``, sim_clock driving the shared executor), like a ROS 2
component container: messages still go through the middleware, but no hop waits for another
process to be scheduled, which is what bounds lockstep sim-time speed on a small machine.
Parameters come from the usual ``--ros-args --params-file`` files (keyed by node name). The
nodes here start lean (no parameter services, no default QoS-event handlers; see
:class:`~dfls_ros.nodes.common.DflsNode`).
"""

from __future__ import annotations

import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from dfls_ros.nodes.common import ParameterError, make_executor
from dfls_ros.process import freeze_startup_heap


def main(args: list[str] | None = None) -> int:
    argv = list(sys.argv if args is None else args)
    with_clock = "--sim-clock" in argv
    argv = [a for a in argv if a != "--sim-clock"]
    rclpy.init(args=argv)
    from dfls_ros.nodes.common import DflsNode

    DflsNode.lean = True  # no parameter services / default QoS-event handlers in here
    from dfls_ros.nodes.ampc_controller import AmpcController
    from dfls_ros.nodes.engine_sim import EngineSim
    from dfls_ros.nodes.fan_sim import FanSim
    from dfls_ros.nodes.reference_profile import ReferenceProfile
    from dfls_ros.nodes.sim_clock import SimClock

    executor = make_executor()
    nodes = []
    code = 0
    try:
        for cls in (EngineSim, FanSim, ReferenceProfile, AmpcController):
            nodes.append(cls())
            executor.add_node(nodes[-1])
        freeze_startup_heap()
        if with_clock:
            clock = SimClock()
            nodes.append(clock)
            executor.add_node(clock)
            try:
                clock.run(executor)
            finally:
                clock.write_status()
        else:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ParameterError as exc:
        print(f"[container] parameter error: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
