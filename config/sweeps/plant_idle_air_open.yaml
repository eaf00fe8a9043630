# dfls-sweep scenario idle_air_open: idle air screw opened (8.5e-5 -> 1.0e-4 m^2) (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_idle_air_open.yaml
throttle:
  a_idle: 0.0001
