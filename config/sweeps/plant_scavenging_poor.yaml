# dfls-sweep scenario scavenging_poor: delivery ratio 0.82 -> 0.78 (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_scavenging_poor.yaml
scavenging:
  eta_del: 0.78
