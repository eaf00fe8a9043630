# dfls-sweep scenario film_heavy: more fuel on the wall film (X 0.30 -> 0.40) (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_film_heavy.yaml
fuel:
  X_film: 0.4
