# dfls-sweep scenario heavy_fan: fan rotor inertia +27 % (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_heavy_fan.yaml
fan:
  I_fan: 0.7
