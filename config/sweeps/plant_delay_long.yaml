# dfls-sweep scenario delay_long: injection-torque delay 30 -> 50 ms (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_delay_long.yaml
combustion:
  tau_d: 0.05
