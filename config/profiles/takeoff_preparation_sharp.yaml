# The paper's take-off preparation with sharp ramp corners (no blending): a sensitivity
# variant of takeoff_preparation.yaml (same timings, the corners at 2 s and 10 s unsmoothed).
#
# The paper gives the shape, not the timing: the thrust reference rises from the idle rating
# (10 kgf) to the hover thrust (80 kgf) "before time step 100" at 0.1 s sampling, i.e. within
# ~10 s; lambda is held low (0.82, rich, for power) until the thrust is stable, then moved to
# the efficient 1.0. Our choice of the unstated timings:
#   0-2 s    hold 10 kgf (idle; the metrics skip these first 2 s)
#   2-10 s   linear ramp 10 -> 80 kgf (8.75 kgf/s), reaches hover at t = 10 s = step 100
#   10-25 s  hold 80 kgf
#   lambda   0.82 until t = 15 s (5 s after the thrust settles), 1 s ramp to 1.0, hold to 25 s
name: takeoff_preparation_sharp
description: >
  Paper section 4.3: thrust 10 kgf idle -> 80 kgf hover (ramp 2-10 s), lambda 0.82 -> 1.0
  (ramp 15-16 s) once the thrust is stable; 25 s.
duration_s: 25.0
thrust_kgf:
  - [0.0, 10.0]
  - [2.0, 10.0]
  - [10.0, 80.0]
lambda:
  - [0.0, 0.82]
  - [15.0, 0.82]
  - [16.0, 1.0]
