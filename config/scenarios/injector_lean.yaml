# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params injector_lean
description: >
  Clogging injector: it delivers 7 % less fuel than commanded, 0.05 g/s less at any command
  (dead-time error). The ECU still reports the command.
actuator_error:
  injector_gain: {value: 0.93, unit: "1"}
  injector_offset: {value: -5.0e-5, unit: kg/s}
