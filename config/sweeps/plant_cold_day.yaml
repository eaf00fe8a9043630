# dfls-sweep scenario cold_day: -10 C day: denser air at the intake and the fan (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_cold_day.yaml
ambient:
  T_amb: 263.15
fan:
  rho_air: 1.341
