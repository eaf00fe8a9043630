# dfls-sweep scenario efficiency_high: peak indicated efficiency 0.42 -> 0.45 (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_efficiency_high.yaml
combustion:
  eta_max: 0.45
