# ROS 2 parameters of fan_sim (the simulated force meter). SI units.
fan_sim:
  ros__parameters:
    plant_params: ""            # same plant file as engine_sim
    seed: 1
    noise_thrust_n: 3.678       # paper: N(0, 0.005) on the [-1, 1] scale of 0..150 kgf
    lag_s: 0.0                  # force meter first-order lag [s]
    offset_n: 0.0               # calibration offset [N]
    profile: ""                 # apply this profile's thrust_output disturbances
    lockstep: false             # true in sim-time runs (reliable sensor stream)
