# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params step_injector
description: >
  Mid-run step: at 18 s (hover, lambda 1) the injector suddenly delivers 8 % less fuel
  (a partly blocked nozzle); the ECU still reports the command.
schedule:
  - {param: actuator_error.injector_gain, at: 18.0, to: 0.92}
