# ROS 2 parameters of reference_profile.
reference_profile:
  ros__parameters:
    profile: takeoff_preparation   # name in config/profiles/ or a YAML path
    rate_hz: 10.0
    preview_horizon_s: 2.0         # >= N2 * dt of the controller (0.8 s)
    preview_dt_s: 0.1
    autostart: true                # the launcher sets false in real time and calls ~/start
    lockstep: false                # true in sim-time runs (a sim_clock participant)
