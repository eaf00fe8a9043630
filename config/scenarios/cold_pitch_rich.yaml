# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params cold_pitch_rich
description: >
  Combination: a cold morning (0 C, air 7 % denser), the blade set of pitch_down (8 % lower pitch), an
  over-delivering injector (+4 %) and a lagging throttle (0.1 s).
weather:
  T_amb_offset: {value: -20.0, unit: K}
fan:
  theta_tip: {value: 0.1978, unit: rad}
actuator_error:
  injector_gain: {value: 1.04, unit: "1"}
  throttle_tau: {value: 0.1, unit: s}
