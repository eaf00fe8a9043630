# dfls-sweep scenario manifold_large: manifold volume +25 % (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_manifold_large.yaml
manifold:
  V_m: 0.0015
