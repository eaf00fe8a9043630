# RBF-LPV adaptive MPC settings (dfls_ros.control.ampc.AMPCConfig). SI units; paths relative
# to config/. Paper section 4.3: N1 = 1, N2 = 8, Nc = 3, epsilon = 0.8, xi = 0.5; TPS 5-90 %,
# fuel 0.0011-0.0055 kg/s (hard); thrust 0-150 kgf, lambda 0.68-1.26 (soft).
# The ROS node (config/ampc_controller.yaml) passes the same keys as dotted parameters
# (mpc.n2, estimator.enabled, ...); AMPCConfig.from_dict accepts both shapes.

model_file: models/rbf_engine.npz    # trained RBF engine network: A, B, one-step prediction
plant_file: plant.yaml               # the controller's (nominal) fan model for C
output_map: speed                    # C of eq. (24): power (paper) | speed (fan-speed based)
speed_row: shaft                     # speed row of A, B: network (paper) | shaft (eq. 1 driven by
                                     # the network's torque); measured choice, see
                                     # docs/control_report.md
u_init: [10.0, 0.0015]               # [TPS %, fuel kg/s] held until the first solve

measurement_limits:                  # outside (or non-finite) -> rejected, fallback command
  engine_torque: [-100.0, 500.0]     # N.m
  engine_speed: [0.0, 2000.0]        # rad/s
  lambda_: [0.3, 3.0]                # -
  thrust: [-500.0, 5000.0]           # N

mpc:
  dt: 0.1                            # s, control period = network sampling interval
  n1: 1
  n2: 8
  nc: 8                              # paper: 3. With Nc 3 the input held after 3 moves lags
                                     # the accelerating reference: 3.7x the thrust RMSE over
                                     # 10 seeds (docs/control_report.md, the ablation)
  epsilon: 0.8                       # weight on scaled output tracking errors, eq. (16)
  xi: 0.25                           # weight on scaled input increments, eq. (16); paper: 0.5
  output_weights: [1.0, 1.0]         # [thrust, lambda] inside epsilon (paper: equal)
  input_weights: [1.0, 4.0]          # [TPS, fuel] inside xi (paper: equal); 4 on fuel moves
                                     # was chosen for an earlier network whose fuel gain was
                                     # 2-4x too low; with the shipped one equal weights track
                                     # better in the ablation (docs/control_report.md), kept
                                     # until measured on the step and hover profiles
  reference: preview                 # preview: the profile's future over the horizon (look
                                     # ahead) | hold: r(k+1) held (the paper's figures match it)
  thrust_error: relative             # absolute (paper) | relative: thrust errors weighted by
                                     # (75 kgf / max(T_ref, 5 kgf))^2, the relative error the
                                     # targets bound; equal to absolute at 75 kgf
  thrust_floor: 49.03325             # N (5 kgf), floor of that weighting
  u_min: [5.0, 0.0011]               # hard: TPS %, fuel kg/s
  u_max: [90.0, 0.0055]
  y_min: [0.0, 0.68]                 # soft: thrust N, lambda
  y_max: [1470.9975, 1.26]           # 150 kgf = 1470.9975 N
  # cost scaling: each range -> [-1, 1] (the constraint ranges, as the paper normalises
  # every signal to [-1, 1]); thrust 150 kgf full range, lambda 0.58
  scale_u: [[5.0, 90.0], [0.0011, 0.0055]]
  scale_y: [[0.0, 1470.9975], [0.68, 1.26]]
  slack_quadratic: 1000.0            # rho_2 on scaled slacks
  slack_linear: 100.0                # rho_1 on scaled slacks (exact penalty)
  eps_abs: 1.0e-4                    # OSQP tolerances on the scaled QP (3e-5 in lambda,
  eps_rel: 1.0e-4                    # 0.0075 kgf in thrust)
  polishing: false                   # measured: same tracking, +12 us/step (see qp.py)
  max_iter: 400
  check_termination: 10              # OSQP convergence check interval (default 25)
  rho: 0.1
  adaptive_rho: true

estimator:
  enabled: true                      # false = the paper's exact setting (no offset removal)
  state_gain: [0.5, 0.5, 0.3]        # per step, [Q_eng, n, lambda] one-step prediction error;
                                     # 1.0 on torque/speed is a little better with exact
                                     # sensors but amplifies the ROS engine_sim's 0.5 rad/s,
                                     # 0.2 N.m noise (AFR +/-5 %); lambda: 0.5 is at the
                                     # stability edge at idle, where the network
                                     # underestimates d lambda / d fuel 2-4x
  output_gain: [0.05, 0.0]           # per step, [thrust (force meter vs fan map), lambda];
                                     # 0.05: force-meter noise leaves ~0.06 kgf jitter
  max_state: [20.0, 50.0, 0.1]       # clip |d_x| [N.m, rad/s, -]
  max_output: [200.0, 0.1]           # clip |d_y| [N, -]

adaptation:                          # online adaptation of the model (dfls_ros/control/
                                     # adaptation.py, docs/control_report.md "Online adaptation")
  enabled: false                     # false = the offline network as trained, re-linearised
                                     # every period (the paper's mode; today's behaviour)
  engine: true                       # RBF output weights of engine_rows (speed row = shaft eq.)
  engine_rows: [torque, lambda]
  row_terms: {torque: full, lambda: gain}   # full: all 30 output weights of the row (25
                                     # Gaussians, bias, linear term); gain: the row's weight
                                     # vector scaled + bias shifted (2 parameters). Measured:
                                     # full on lambda learns idle data that are wrong in the
                                     # ramp (AFR +/-5 % at 1000 m), gain does not
  row_scale: {lambda: 0.3}           # lambda row: prior, per-step and total bounds x 0.3
  fan_thrust: true                   # thrust gain g_T of the fan map (output map C, y1)
  fan_load: true                     # load gain g_P of the fan power (shaft row)
  forgetting: 0.995                  # per accepted update (memory ~200 updates = 20 s)
  prior_std: 0.05                    # std of each network weight, normalised (P0 = std^2 I)
  prior_std_fan: 0.1                 # std of each fan factor [-]
  trace_max: 1.0                     # cap of trace(P), x trace(P0): never above the prior
  trace_min: 0.02                    # floor of trace(P), x trace(P0): stays alert
  noise:                             # sensor noise std: the unit of dead zones and monitor
    torque: 0.2                      # N.m (ROS engine_sim; dfls-sim: exact)
    speed: 0.5                       # rad/s (ROS engine_sim; dfls-sim: exact)
    thrust: 3.68                     # N (0.375 kgf, the force meter of dfls-sim)
    lambda: 0.00145                  # - (the lambda sensor of dfls-sim)
  dead_zone: 4.0                     # information check: a-priori error filtered over
  dead_zone_tau_s: 0.5               # 0.5 s must leave 4 stds of the filtered noise (3: a
                                     # filtered-noise excursion passes it in ~6 % of 25 s runs)
  model_residual: {lambda: 0.0067}   # added to a row's dead zone: the offline network's own
                                     # one-step error (lambda: its validation MAPE, 0.67 %,
                                     # models/rbf_engine.npz meta); below it the lambda row
                                     # learnt the network's transient residual on the nominal
                                     # plant (nominal AFR +0.57 % vs +0.51 % without)
  max_sample_weight: 0.1             # a sample corrects at most 10 % of its a-priori error
                                     # (RLS gain capped): an average over >= 10 samples; 1 =
                                     # plain RLS, where the trace floor let one 3-sigma force-
                                     # meter sample move the thrust gain 1.4 % at 80 kgf
  fan_resolution: 0.004              # fan gains (in place of max_sample_weight): weight <=
                                     # 0.004 / (noise / value), one noise std moves a gain <=
                                     # 0.4 %: force meter at idle (10 kgf) 0.11, at 80 kgf 0.85
  max_step: 0.03                     # per-step weight change, 2-norm per row (normalised)
  max_total: 0.6                     # total change against the offline weights, 2-norm per
                                     # row (~10 % of a row's weight norm: 6.8 torque, 5.7 lambda)
  fan_max_step: 0.02                 # per-step change of a fan factor [-]
  fan_range: [0.75, 1.25]            # bounds of a fan factor (offline: 1)
  rest_start: true                   # fan gains from the first sample's rest point: Q /
                                     # modelled load = load gain = (air density) thrust gain,
                                     # weighted by the readings' precision (rest_noise) as a
                                     # force-meter sample (fan_resolution), fan_max_step/period;
                                     # the thrust target dropped if the force meter disagrees
  rest_window_s: 2.0                 # noisy readings: the rest start also fits the shaft
                                     # equation over the idle hold (reference held, speed in
                                     # the band, <= 2 s; ends at the first sign of motion) and
                                     # moves both gains towards it by fan_resolution / its
                                     # std. error (graph: 19 samples, SE 1.5 %); 0 = first only
  rest_speed_band: 0.05              # the window ends when the speed leaves +/-5 % of the
                                     # first sample's (a fast transient)
  rest_thrust_std: 0.0               # rel. std of the thrust gain about the load gain (blade
                                     # sets: 8 % less pitch = thrust 0.917, load 0.893)
  rest_check: 0.02                   # the second sample confirms the rest point: its shaft-
                                     # equation residual / Q(0) (= the ratio's rel. error)
                                     # within 0.02 + 4 noise stds, speed within the band
  rest_noise: null                   # the torque / speed readings' own noise {torque: N.m,
                                     # speed: rad/s}; null = the bench's: dfls-sim tells its
                                     # own (exact: weight 1; --noise-torque/--noise-speed:
                                     # those), the ROS graph's node uses noise.torque/speed
                                     # (the engine_sim's 0.2 / 0.5: at idle weight 0.08); a
                                     # value given here wins everywhere
  learn_after_command: true          # the learning update runs after the command is out
                                     # (off the sample -> command path; the node calls
                                     # AMPC.learn(), else the next step runs it first)
  input_margin: 0.1                  # frozen outside the network's training box + 0.1
  monitor_tau_s: 3.0                 # one-step prediction error EWMAs, adapted vs offline
  monitor_margin: 1.2                # fallback to offline when adapted > 1.2 x offline + 4
  monitor_floor: 4.0                 # (squared noise stds; 1: false alarms in a ramp)
  monitor_min_s: 2.0                 # judged after 2 s of data
  fallback_hold_s: 2.0               # a part that fell back stays frozen 2 s
  reset_error: 8.0                   # covariance reset: 0.5 s EWMA error above 8 noise stds
  reset_interval_s: 5.0              # (a plant change), at most once per 5 s
