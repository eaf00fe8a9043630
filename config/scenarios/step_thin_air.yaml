# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params step_thin_air
description: >
  Mid-run step: at 18 s (hover, lambda 1), the air density on engine and fan drops 8 %
  at once (ambient pressure x0.92), the hardest fan-side disturbance.
schedule:
  - {param: weather.p_amb_factor, at: 18.0, to: 0.92}
