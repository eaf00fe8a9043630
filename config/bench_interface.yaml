# The bench interface contract: every topic between the bench (simulated or real) and the
# controller. SI units on the wire (REP-103). `dfls_ros/interface.py` is the only code that reads
# this file; a test checks the running graph against it.
#
# direction: bench_to_controller | controller_to_bench | reference_to_controller |
#            controller_to_observer
# range (optional): the quantity's physical / measuring range [lo, hi] in SI; a message with a
#   value outside is not a reading and is rejected by every subscriber (BenchInterface.
#   decode_checked). Commands have none: the bench clamps them to the actuator limits.
# qos: sensor = best_effort, keep_last(5), volatile
#      command = reliable, keep_last(1), volatile
#      latched = reliable, keep_last(1), transient_local
version: 1
namespace: /dfls
topics:
  - name: /dfls/engine/shaft
    type: sensor_msgs/msg/JointState
    direction: bench_to_controller
    rate_hz: 20.0
    qos: sensor
    frame_id: crankshaft
    signals:
      - {name: engine_speed, field: "velocity[0]", unit: rad/s,
         meaning: "crankshaft angular speed (torque and speed measuring unit)",
         range: [-100.0, 2000.0]}
      - {name: engine_torque, field: "effort[0]", unit: N.m,
         meaning: "engine brake torque Q_eng, eq. (2)", range: [-500.0, 1000.0]}
  - name: /dfls/engine/lambda
    type: sensor_msgs/msg/JointState   # a stamped scalar: common_interfaces has no other
    direction: bench_to_controller
    rate_hz: 20.0
    qos: sensor
    frame_id: lambda_sensor
    signals:
      - {name: lambda, field: "position[0]", unit: "1",
         meaning: "normalised air-fuel ratio, eq. (3) (wide-band lambda sensor)",
         range: [0.0, 10.0]}
  - name: /dfls/engine/manifold_pressure
    type: sensor_msgs/msg/FluidPressure
    direction: bench_to_controller
    rate_hz: 20.0
    qos: sensor
    frame_id: intake_manifold
    signals:
      - {name: manifold_pressure, field: fluid_pressure, unit: Pa,
         meaning: "intake manifold absolute pressure", range: [0.0, 500000.0]}
  - name: /dfls/engine/actuators
    type: sensor_msgs/msg/JointState
    direction: bench_to_controller
    rate_hz: 20.0
    qos: sensor
    frame_id: ecu
    joint_names: [throttle, fuel_injector]
    signals:
      - {name: throttle_actual, field: "position[0]", unit: "1",
         meaning: "measured throttle opening as a fraction 0..1 (TPS/100)",
         range: [-0.05, 1.05]}
      - {name: fuel_flow_actual, field: "velocity[1]", unit: kg/s,
         meaning: "measured fuel injection mass flow", range: [-0.001, 0.05]}
  - name: /dfls/fan/thrust
    type: geometry_msgs/msg/WrenchStamped
    direction: bench_to_controller
    rate_hz: 20.0
    qos: sensor
    frame_id: force_meter
    signals:
      - {name: thrust, field: wrench.force.z, unit: N,
         meaning: "ducted fan thrust T_DF measured by the force meter (up is +z)",
         range: [-5000.0, 10000.0]}
  - name: /dfls/cmd/actuators
    type: std_msgs/msg/Float64MultiArray
    direction: controller_to_bench
    rate_hz: 10.0
    qos: command
    signals:
      - {name: throttle_cmd, field: "data[0]", unit: "1",
         meaning: "throttle set-point as a fraction 0..1 (TPS/100), limits 0.05..0.90"}
      - {name: fuel_flow_cmd, field: "data[1]", unit: kg/s,
         meaning: "fuel injection set-point, limits 0.0011..0.0055"}
  - name: /dfls/reference
    type: trajectory_msgs/msg/JointTrajectory
    direction: reference_to_controller
    rate_hz: 10.0
    qos: latched
    joint_names: [thrust, lambda]
    signals:
      - {name: thrust_ref, field: "points[k].positions[0]", unit: N,
         meaning: "thrust reference at header.stamp + points[k].time_from_start (preview)",
         range: [0.0, 5000.0]}
      - {name: lambda_ref, field: "points[k].positions[1]", unit: "1",
         meaning: "normalised AFR reference (preview)", range: [0.3, 3.0]}
  - name: /dfls/controller/prediction
    type: trajectory_msgs/msg/JointTrajectory
    direction: controller_to_observer
    rate_hz: 10.0
    qos: command
    joint_names: [thrust, lambda]
    signals:
      - {name: thrust_pred, field: "points[k].positions[0]", unit: N,
         meaning: "controller's predicted thrust over its horizon"}
      - {name: lambda_pred, field: "points[k].positions[1]", unit: "1",
         meaning: "controller's predicted lambda over its horizon"}

# What every bench side (simulated, device, a real driver) does with the commands and how it
# looks in operation; `dfls-conformance` checks it clause by clause (docs/bench_driver.md).
# SI units; throttle as a fraction 0..1.
bench_semantics:
  command_topic: /dfls/cmd/actuators
  feedback_topic: /dfls/engine/actuators  # the applied inputs: what the actuators really do
  feedback: {throttle_cmd: throttle_actual, fuel_flow_cmd: fuel_flow_actual}
  # actuator limits: a command outside is clamped to them (or rejected and counted)
  limits: {throttle_cmd: [0.05, 0.90], fuel_flow_cmd: [0.0011, 0.0055]}
  # the applied inputs without a valid command (start, watchdog, disarmed, e-stop)
  idle: {throttle_cmd: 0.05, fuel_flow_cmd: 0.0011}
  # the applied inputs follow a valid command within one control period (1 / command rate_hz)
  # plus the time of slewing at these rates [1/s, kg/s per s] (a bench may rate-limit its
  # actuators, no slower than this); idle (watchdog, disarm, e-stop) comes at once
  slew_rates: {throttle_cmd: 1.0, fuel_flow_cmd: 0.01}
  nonfinite_commands: ignore    # NaN/inf: rejected (counted); they do not feed the watchdog
  command_timeout_s: 0.5        # no valid command for this long -> idle
  # after a watchdog trip: a bench without arming follows the next valid command; a bench
  # with arming stays idle until it is armed again (arming.arm)
  resume_after_timeout: {without_arming: follow, with_arming: rearm}
  # stamps vs the receiver's clock (the controller's staleness limit is 3 control periods);
  # across two hosts this includes their clock offset (docs/bench_protocol.md, "Time")
  max_stamp_age_s: 0.3
  max_stamp_future_s: 0.1
  # SI magnitudes of a bench from engine off to rated speed, inside the physical `range`:
  # a reading outside is a unit/scale error (rpm reads ~10x, kPa 1000x off)
  envelope:
    engine_speed: [0.0, 800.0]              # rad/s (over-speed trip 750)
    manifold_pressure: [10000.0, 120000.0]  # Pa, absolute
  # optional: a bench with arming and e-stop offers exactly these (std_srvs/Trigger services;
  # the e-stop topic std_msgs/Bool, reliable + transient_local)
  arming:
    arm: /bench_driver/arm
    disarm: /bench_driver/disarm
    estop: /bench_driver/estop
    clear_estop: /bench_driver/clear_estop
    estop_topic: /dfls/estop
