# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params throttle_lag
description: >
  Slow throttle servo and a mis-set linkage: the plate follows the command with a 0.15 s
  first-order lag and sits 1.5 % TPS above it.
actuator_error:
  throttle_tau: {value: 0.15, unit: s}
  throttle_offset: {value: 1.5, unit: "%"}
