# Thrust steps up and down across the operating range at lambda 1.0, then a lambda step at
# constant thrust: exercises the LPV model away from the take-off path, including load
# reductions (which the take-off profile never asks for). Steps are true discontinuities
# (two breakpoints at the same time).
name: steps_up_down
description: >
  Thrust steps 30 -> 60 -> 90 -> 45 -> 70 kgf every 6 s at lambda 1.0, then lambda 1.0 -> 0.9
  at 70 kgf; 36 s.
duration_s: 36.0
thrust_kgf:
  - [0.0, 30.0]
  - [3.0, 30.0]
  - [3.0, 60.0]
  - [9.0, 60.0]
  - [9.0, 90.0]
  - [15.0, 90.0]
  - [15.0, 45.0]
  - [21.0, 45.0]
  - [21.0, 70.0]
lambda:
  - [0.0, 1.0]
  - [27.0, 1.0]
  - [27.0, 0.9]
