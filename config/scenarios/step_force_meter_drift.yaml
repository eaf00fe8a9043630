# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params step_force_meter_drift
description: >
  Sensor limit (issue 12, item 3), mid-run: at 18 s the force meter's zero jumps by -3 kgf
  (a cable knocked); the controller follows its reading, the true thrust rises 3 kgf. Not
  counted in the adaptation targets.
schedule:
  - {param: sensor_error.thrust_bias, at: 18.0, to: -29.42}
