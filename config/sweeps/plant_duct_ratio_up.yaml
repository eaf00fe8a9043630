# dfls-sweep scenario duct_ratio_up: duct exit area ratio 1.00 -> 1.05 (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_duct_ratio_up.yaml
fan:
  area_ratio: 1.05
