# dfls-sweep scenario fuel_lhv_low: fuel heating value -2.3 % (43 -> 42 MJ/kg) (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_fuel_lhv_low.yaml
fuel:
  H_u: 42000000.0
