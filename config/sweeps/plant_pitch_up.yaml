# dfls-sweep scenario pitch_up: blade tip pitch +0.01 rad (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_pitch_up.yaml
fan:
  theta_tip: 0.225
