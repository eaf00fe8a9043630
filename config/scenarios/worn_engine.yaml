# Scenario (dfls_ros/plant/drift.py, docs/plant.md): dfls-sim --plant-params worn_engine
description: >
  Worn engine: indicated efficiency -8 % (rings, deposits), friction +20 % (bearings,
  piston), crankcase compression down so that the delivery ratio is 4 % lower (seals).
wear:
  eta_factor: {value: 0.92, unit: "1"}
  friction_factor: {value: 1.2, unit: "1"}
  delivery_factor: {value: 0.96, unit: "1"}
