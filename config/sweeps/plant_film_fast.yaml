# dfls-sweep scenario film_fast: faster wall-film evaporation (0.25 -> 0.15 s) (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_film_fast.yaml
fuel:
  tau_film: 0.15
