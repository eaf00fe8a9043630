# ROS 2 parameters of sim_clock (lockstep simulated time).
sim_clock:
  ros__parameters:
    step_s: 0.1                 # = the control period; engine_sim publishes every 20 Hz sample in between
    speed: 0.0                  # 0 = as fast as possible; 1.0 = real time
    duration_s: 0.0
    participants: [engine_sim]
    ack_timeout_s: 10.0          # wall s; a tick advanced without all acks breaks repeatability
    retry_s: 0.25               # repeat an unacknowledged tick (identical messages)
    start_timeout_s: 30.0
    autostart: true             # false: wait for ~/start (dfls-bench --compose)
