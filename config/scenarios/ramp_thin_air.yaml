# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params ramp_thin_air
description: >
  Mid-run ramp: at 12 s (in the hover), the air density on engine and fan goes x0.9 over 5 s
  (ambient pressure ramp, e.g. a weather front compressed in time).
schedule:
  - {param: weather.p_amb_factor, at: 12.0, over: 5.0, to: 0.9}
