# dfls-sweep scenario friction_high: friction +18 % at zero speed, +20 % growth (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_friction_high.yaml
friction:
  fmep_0: 65000.0
  fmep_2: 120000.0
