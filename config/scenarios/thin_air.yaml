# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params thin_air
description: >
  Air 10 % thinner on both engine and fan (ambient pressure x0.9, same temperature): the
  fan-side drift of issue 12 (thrust error -5.4 % with the shipped AMPC).
weather:
  p_amb_factor: {value: 0.9, unit: "1"}
