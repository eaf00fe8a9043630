# ROS 2 parameters of ampc_controller. The MPC's full settings are in ampc_config; the tuning
# knobs of eq. (16) below override it when set (nan / 0 / "" = keep the file's value).
ampc_controller:
  ros__parameters:
    controller: ampc            # ampc | ampc-paper | ampc-speed | linear-mpc | sl-mpc | pi-lut
    ampc_config: ampc.yaml
    period_s: 0.1
    stale_periods: 3.0          # sensor older than 3 periods -> safe state
    max_wait_s: 0.08            # > one sensor period: the first fresh sample triggers the period
    reference_timeout_s: 1.0
    lockstep: false
    initial_tps_pct: 5.0
    initial_fuel_kg_s: 0.0011
    use_applied_input: true     # u(t-1) from /dfls/engine/actuators (no wind-up when disarmed)
    mpc.epsilon: .nan
    mpc.xi: .nan
    mpc.n2: 0
    mpc.nc: 0
    estimator.enabled: ""
