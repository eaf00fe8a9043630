# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params cold_day
description: >
  Cold day: -10 C instead of 20 C at the same pressure. Air density 11.4 % higher at the
  engine and the fan.
weather:
  T_amb_offset: {value: -30.0, unit: K}
