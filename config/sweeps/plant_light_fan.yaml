# dfls-sweep scenario light_fan: fan rotor inertia -18 % (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_light_fan.yaml
fan:
  I_fan: 0.45
