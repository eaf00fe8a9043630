# dfls-sweep scenario altitude_2000m: 2000 m ISA (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_altitude_2000m.yaml
ambient:
  p_amb: 79495.0
  T_amb: 275.15
fan:
  rho_air: 1.007
