# dfls-sweep scenario efficiency_low: peak indicated efficiency 0.42 -> 0.38 (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_efficiency_low.yaml
combustion:
  eta_max: 0.38
