# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params hot_altitude_worn
description: >
  Combination: a hot day at 1000 m (p x0.887, 30 C, air density 11 % lower), a worn engine
  (efficiency -5 %, friction +10 %) and a 4 % lean injector.
weather:
  p_amb_factor: {value: 0.887, unit: "1"}
  T_amb_offset: {value: 10.0, unit: K}
wear:
  eta_factor: {value: 0.95, unit: "1"}
  friction_factor: {value: 1.1, unit: "1"}
actuator_error:
  injector_gain: {value: 0.96, unit: "1"}
