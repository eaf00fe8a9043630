# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params hot_day
description: >
  Hot day: 35 C instead of 20 C at the same pressure. Intake and manifold air 15 K warmer,
  air density 4.9 % lower at the engine and the fan.
weather:
  T_amb_offset: {value: 15.0, unit: K}
