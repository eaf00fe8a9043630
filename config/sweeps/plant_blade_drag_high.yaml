# dfls-sweep scenario blade_drag_high: blade profile drag +25 % (worn blades) (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_blade_drag_high.yaml
fan:
  cd_0: 0.025
