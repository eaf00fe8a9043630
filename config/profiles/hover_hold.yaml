# Hover hold at 80 kgf, lambda 1.0, with a thrust disturbance the controller's models do not
# know: from t = 8 s an extra 4 kgf *downward* force acts on the force meter (kind
# thrust_output: added by the simulator to the true thrust, e.g. a payload hooked on / a
# ground-effect change), removed again at t = 20 s. The fan model (the controller's C matrix)
# does not see it, so only the output-disturbance estimator can remove the offset: with the
# estimator switched off (the paper's setting) a steady thrust error of ~4 kgf remains.
name: hover_hold
description: >
  Hover 80 kgf at lambda 1.0 for 30 s; a -4 kgf true-thrust disturbance from 8 s to 20 s.
duration_s: 30.0
thrust_kgf:
  - [0.0, 80.0]
lambda:
  - [0.0, 1.0]
disturbances:
  - {kind: thrust_output, t_s: 8.0, value_kgf: -4.0, note: "4 kgf load hooked on"}
  - {kind: thrust_output, t_s: 20.0, value_kgf: 4.0, note: "load removed"}
