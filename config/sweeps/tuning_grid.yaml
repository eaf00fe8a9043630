# A small tuning grid (dfls-sweep config/sweeps/tuning_grid.yaml): Nc x xi of the shipped
# AMPC on the nominal plant and two mismatches, 3 seeds, 108 runs.
name: tuning_grid
profiles: [takeoff_preparation]
controllers: [ampc]
seeds: 3
scenarios: {nominal: null, hot_day: config/sweeps/plant_hot_day.yaml,
            heavy_fan: config/sweeps/plant_heavy_fan.yaml}
settings:
  design: grid
  params:
    mpc.nc: [3, 5, 8]
    mpc.xi: [0.1, 0.25, 0.5, 1.0]
