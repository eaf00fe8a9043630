# dfls-sweep scenario hot_day: 35 C day: warmer intake air, thinner air at the fan (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_hot_day.yaml
ambient:
  T_amb: 308.15
fan:
  rho_air: 1.146
