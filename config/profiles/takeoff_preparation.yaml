# The paper's vertical take-off thrust preparation (section 4.3, figs. 23-26).
#
# The paper gives the shape, not the timing: the thrust reference rises from the idle rating
# (10 kgf) to the hover thrust (80 kgf) "before time step 100" at 0.1 s sampling, i.e. within
# ~10 s; lambda is held low (0.82, rich, for power) until the thrust is stable, then moved to
# the efficient 1.0. Our choice of the unstated timings:
#   0-2 s    hold 10 kgf (idle; the metrics skip these first 2 s)
#   2-10 s   ramp 10 -> 80 kgf: linear at 10 kgf/s between the breakpoints 2.5 s and 9.5 s,
#            with 1 s parabolic blends at both corners (smooth_s: the reference is the 1 s
#            moving average of the broken line, so it leaves 10 kgf at t = 2.0 s and reaches
#            80 kgf at t = 10.0 s = step 100 with a continuous slope: a jerk-limited schedule,
#            as a real take-off sequence is; takeoff_preparation_sharp.yaml has the corners)
#   10-25 s  hold 80 kgf
#   lambda   0.82 until t = 15 s (5 s after the thrust settles), 1 s linear ramp to 1.0
name: takeoff_preparation
description: >
  Paper section 4.3: thrust 10 kgf idle -> 80 kgf hover (ramp 2-10 s, 1 s blended corners),
  lambda 0.82 -> 1.0 (ramp 15-16 s) once the thrust is stable; 25 s.
duration_s: 25.0
smooth_s: {thrust: 1.0, lambda: 0.0}
thrust_kgf:
  - [0.0, 10.0]
  - [2.5, 10.0]
  - [9.5, 80.0]
lambda:
  - [0.0, 0.82]
  - [15.0, 0.82]
  - [16.0, 1.0]
