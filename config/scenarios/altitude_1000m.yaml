# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params altitude_1000m
description: >
  Bench at 1000 m (ISA): ambient pressure 89 875 Pa (x0.887), 281.65 K; air density 7.7 %
  lower at the engine and the fan.
weather:
  p_amb_factor: {value: 0.887, unit: "1"}
  T_amb_offset: {value: -11.5, unit: K}
