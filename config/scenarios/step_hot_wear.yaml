# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params step_hot_wear
description: >
  Mid-run combination: a warm start (25 C), then at 18 s the intake air jumps 15 K warmer
  (hot exhaust recirculated into the test cell) while the friction steps up 15 % (a bearing
  running hot), and from 19 s the efficiency falls 5 % over 2 s.
weather:
  T_amb_offset: {value: 5.0, unit: K}
schedule:
  - {param: weather.T_amb_offset, at: 18.0, to: 20.0}
  - {param: wear.friction_factor, at: 18.0, to: 1.15}
  - {param: wear.eta_factor, at: 19.0, over: 2.0, to: 0.95}
