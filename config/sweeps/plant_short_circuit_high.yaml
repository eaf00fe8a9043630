# dfls-sweep scenario short_circuit_high: short-circuit loss 0.10 -> 0.13 (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_short_circuit_high.yaml
scavenging:
  k_f0: 0.13
