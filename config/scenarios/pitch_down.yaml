# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params pitch_down
description: >
  Blade set with an 8 % lower tip pitch (0.198 rad instead of 0.215 rad), e.g. a swapped or
  mis-set blade set: less thrust and torque per speed. Static (the fan map is built once).
fan:
  theta_tip: {value: 0.1978, unit: rad}
