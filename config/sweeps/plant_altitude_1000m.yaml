# dfls-sweep scenario altitude_1000m: 1000 m ISA: lower ambient pressure and air density (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_altitude_1000m.yaml
ambient:
  p_amb: 89875.0
  T_amb: 281.65
fan:
  rho_air: 1.112
