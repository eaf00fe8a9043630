# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params lambda_sensor_bias
description: >
  Sensor limit (issue 12, item 3): an aged lambda sensor reads 0.02 lean (lambda + 0.02);
  the controller runs the engine 0.02 richer than the reference. Not counted in the
  adaptation targets.
sensor_error:
  lambda_bias: {value: 0.02, unit: "1"}
