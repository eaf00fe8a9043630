# dfls-sweep scenario friction_low: friction -18 % at zero speed (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_friction_low.yaml
friction:
  fmep_0: 45000.0
