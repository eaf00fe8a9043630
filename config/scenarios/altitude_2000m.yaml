# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params altitude_2000m
description: >
  Bench at 2000 m (ISA): ambient pressure 79 495 Pa (x0.785), 275.15 K; air density 16.4 %
  lower at the engine and the fan.
weather:
  p_amb_factor: {value: 0.7846, unit: "1"}
  T_amb_offset: {value: -18.0, unit: K}
