# dfls-sweep scenario pitch_down: blade tip pitch -0.01 rad (simulated plant only; the controller keeps
# its nominal model). dfls-sim --plant-params config/sweeps/plant_pitch_down.yaml
fan:
  theta_tip: 0.205
