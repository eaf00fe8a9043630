# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params force_meter_bias
description: >
  Sensor limit (issue 12, item 3): the force meter reads 2 % high plus a 2 kgf zero offset.
  The controller tracks the reading, so the true thrust is low by about 2 kgf + 2 %; no
  adaptation can correct it. Not counted in the adaptation targets.
sensor_error:
  thrust_gain: {value: 1.02, unit: "1"}
  thrust_bias: {value: 19.6133, unit: N}
