# Graph mode check (docs/sweep_report.md, "Graph vs offline"): the shipped AMPC with and without
# its disturbance estimator on the nominal plant and 7 scenarios of the library
# (config/scenarios) x 3 seeds = 48 offline runs of the take-off profile, 10 of them sampled
# (seed 0) again through the ROS graph in sim time (dfls-bench --sim-time --max-speed):
#   dfls-sweep config/sweeps/graph_check.yaml --out sweeps/graph_check
name: graph_check
profiles: [takeoff_preparation]
controllers: [ampc, ampc-noest]
seeds: 3
scenarios: {nominal: null, thin_air: thin_air, hot_day: hot_day, worn_engine: worn_engine,
            step_injector: step_injector, lambda_sensor_bias: lambda_sensor_bias,
            throttle_lag: throttle_lag, step_thin_air: step_thin_air}
graph: {runs: 10, seed: 0}
