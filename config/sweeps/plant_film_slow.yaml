# dfls-sweep scenario film_slow: slower wall-film evaporation (0.25 -> 0.40 s) (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_film_slow.yaml
fuel:
  tau_film: 0.4
