# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params injector_rich
description: >
  Over-delivering injector (swapped for a larger one, or a high fuel pressure): 6 % more
  fuel than commanded plus 0.03 g/s. The ECU still reports the command.
actuator_error:
  injector_gain: {value: 1.06, unit: "1"}
  injector_offset: {value: 3.0e-5, unit: kg/s}
