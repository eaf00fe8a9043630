# ROS 2 parameters of engine_sim (the simulated bench's engine side). SI units.
engine_sim:
  ros__parameters:
    plant_params: ""            # YAML overriding config/plant.yaml ("" = nominal plant)
    publish_rate_hz: 20.0       # sensor rate and plant step [Hz]
    initial_tps_pct: 5.0        # initial equilibrium (the launcher trims it to the profile)
    initial_fuel_kg_s: 0.0011
    command_timeout_s: 0.5      # no valid command for this long -> idle
    lockstep: false             # true in sim-time runs (driven by sim_clock)
    seed: 0
    noise_speed_rad_s: 0.5      # 1-sigma sensor noise
    noise_torque_nm: 0.2
    noise_lambda: 0.00145       # paper: N(0, 0.005) on the [-1, 1] scale of lambda 0.68..1.26
    noise_pressure_pa: 100.0
