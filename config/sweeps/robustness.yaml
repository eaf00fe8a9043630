# The robustness campaign of docs/sweep_report.md: 4 controllers x 25 plant scenarios
# (nominal + 24 parameter mismatches of the simulated plant) x 10 seeds = 1000 runs of
# the take-off preparation profile. Run from the repository root:
#   dfls-sweep config/sweeps/robustness.yaml --out sweeps/robustness \
#              --report docs/sweep_report.md --figures docs/figures
name: robustness
profiles: [takeoff_preparation]
controllers: [ampc, ampc-noest, ampc-paper, linear-mpc]
seeds: 10
scenarios:
  nominal: null
  hot_day: config/sweeps/plant_hot_day.yaml
  cold_day: config/sweeps/plant_cold_day.yaml
  altitude_1000m: config/sweeps/plant_altitude_1000m.yaml
  altitude_2000m: config/sweeps/plant_altitude_2000m.yaml
  heavy_fan: config/sweeps/plant_heavy_fan.yaml
  light_fan: config/sweeps/plant_light_fan.yaml
  film_heavy: config/sweeps/plant_film_heavy.yaml
  film_slow: config/sweeps/plant_film_slow.yaml
  film_fast: config/sweeps/plant_film_fast.yaml
  delay_long: config/sweeps/plant_delay_long.yaml
  friction_high: config/sweeps/plant_friction_high.yaml
  friction_low: config/sweeps/plant_friction_low.yaml
  efficiency_low: config/sweeps/plant_efficiency_low.yaml
  efficiency_high: config/sweeps/plant_efficiency_high.yaml
  throttle_dirty: config/sweeps/plant_throttle_dirty.yaml
  idle_air_open: config/sweeps/plant_idle_air_open.yaml
  manifold_large: config/sweeps/plant_manifold_large.yaml
  scavenging_poor: config/sweeps/plant_scavenging_poor.yaml
  short_circuit_high: config/sweeps/plant_short_circuit_high.yaml
  blade_drag_high: config/sweeps/plant_blade_drag_high.yaml
  pitch_up: config/sweeps/plant_pitch_up.yaml
  pitch_down: config/sweeps/plant_pitch_down.yaml
  duct_ratio_up: config/sweeps/plant_duct_ratio_up.yaml
  fuel_lhv_low: config/sweeps/plant_fuel_lhv_low.yaml
