# dfls-sweep scenario throttle_dirty: throttle discharge coefficient 0.82 -> 0.75 (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_throttle_dirty.yaml
throttle:
  c_discharge: 0.75
