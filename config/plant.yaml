# Physical DFLS plant: two-stroke mean value engine model (MVEM) + ducted fan (BET/momentum).
# Every parameter: value, unit, one-line meaning. SI units. Paper: section 2, eqs. (1)-(7).
# Calibration notes: docs/plant.md. Override any value with `load_plant_params(overrides=...)`
# or a YAML file of the same shape holding only the keys to change (`--plant-params FILE`).
# The last four groups (weather, wear, actuator_error, sensor_error) are the drift and faults of
# a real bench, neutral here; a scenario file (config/scenarios/) may also move them during a
# run with a `schedule` (dfls_ros/plant/drift.py, docs/plant.md "Drift and scenarios").

# Thrust relation (a model option, not a number): fan_speed = the BET thrust of the fan at the
# shaft's speed (physically right in transients; the default) | absorbed_power = the paper's
# section 2.3, the thrust of the fan absorbing the engine output power Q_eng * omega (equal at
# every equilibrium). config/plant_paper.yaml selects the paper's. docs/plant.md "Thrust relation".
thrust_model: fan_speed

ambient:
  p_amb: {value: 101325.0, unit: Pa, meaning: ambient (upstream of throttle) pressure}
  T_amb: {value: 293.15, unit: K, meaning: ambient air temperature}
  R_air: {value: 287.05, unit: J/(kg.K), meaning: specific gas constant of air}
  gamma: {value: 1.4, unit: "1", meaning: ratio of specific heats of air}

throttle:
  d_throttle: {value: 0.036, unit: m, meaning: throttle bore diameter (one per cylinder)}
  n_throttles: {value: 2.0, unit: "1", meaning: number of throttle bodies (twin)}
  c_discharge: {value: 0.82, unit: "1", meaning: throttle discharge coefficient}
  a_idle: {value: 8.5e-5, unit: m^2, meaning: idle bypass (air screw) area open at any TPS}
  tps_closed: {value: 0.0, unit: "%", meaning: TPS at which the throttle plate is closed}

manifold:
  V_m: {value: 1.2e-3, unit: m^3, meaning: intake manifold volume (both runners)}
  T_m: {value: 300.0, unit: K, meaning: manifold air temperature (isothermal filling model)}
  pr_lin: {value: 0.97, unit: "1", meaning: pressure ratio above which throttle flow is linearised to zero at 1}

scavenging:
  V_d: {value: 6.25e-4, unit: m^3, meaning: swept volume (HIRTH 3203-class 625 cm^3 twin)}
  eta_del: {value: 0.82, unit: "1", meaning: delivery ratio at manifold density (crankcase pumping)}
  k_f0: {value: 0.10, unit: "1", meaning: short-circuit loss fraction k_f, base value}
  k_f_dr: {value: 0.08, unit: "1", meaning: k_f increase per unit delivery ratio (over-scavenging)}
  k_f_n: {value: 0.21, unit: "1", meaning: k_f increase at zero speed, (1 - omega/omega_ref)^2 law (mistuned exhaust)}
  omega_ref: {value: 680.0, unit: rad/s, meaning: speed of the tuned exhaust / rated speed (6500 rpm)}

fuel:
  X_film: {value: 0.30, unit: "1", meaning: fraction of injected fuel deposited on the wall film (slow path)}
  tau_film: {value: 0.25, unit: s, meaning: wall-film evaporation time constant}
  L_th: {value: 14.7, unit: "1", meaning: stoichiometric air-fuel ratio, eq. (3)}
  H_u: {value: 43.0e+6, unit: J/kg, meaning: lower heating value of the fuel, eq. (1)}

combustion:
  eta_max: {value: 0.42, unit: "1", meaning: peak indicated thermal efficiency eta_i}
  lambda_pmax: {value: 0.80, unit: "1", meaning: lambda of maximum power at fixed air flow}
  k_lambda: {value: 1.0, unit: "1", meaning: curvature of the power-vs-lambda parabola (lean limit at lambda_pmax + 1/sqrt(k))}
  omega_sc: {value: 145.0, unit: rad/s, meaning: speed at which scavenging/combustion quality is 1/2}
  n_sc: {value: 2.0, unit: "1", meaning: "exponent of eta_sc = 1 / (1 + (omega_sc / omega)^n_sc)"}
  dr_50: {value: 0.735, unit: "1", meaning: delivery ratio at which combustion quality eta_dr is 1/2 (part-load misfire)}
  dr_width: {value: 0.046, unit: "1", meaning: width of the logistic eta_dr(DR)}
  tau_d: {value: 0.03, unit: s, meaning: injection-torque delay tau_d of eq. (1) (3rd-order Erlang approximation)}

friction:
  fmep_0: {value: 0.55e+5, unit: Pa, meaning: friction mean effective pressure at zero speed}
  fmep_2: {value: 1.0e+5, unit: Pa, meaning: fmep growth at omega_ref (quadratic in speed)}
  k_pump: {value: 1.0, unit: "1", meaning: pumping loss factor on (p_amb - p_m) mean effective pressure}

crankshaft:
  I_engine: {value: 0.035, unit: kg.m^2, meaning: crankshaft + flywheel + magneto inertia}
  omega_min: {value: 60.0, unit: rad/s, meaning: speed floor of the model (below it the engine is stalled)}

transmission:
  gear_ratio: {value: 1.75, unit: "1", meaning: belt ratio engine speed / fan speed}

fan:
  R_tip: {value: 0.50, unit: m, meaning: blade tip radius R}
  R_hub: {value: 0.15, unit: m, meaning: hub radius}
  n_blades: {value: 6.0, unit: "1", meaning: blade number B of eqs. (4)-(5)}
  chord_root: {value: 0.095, unit: m, meaning: blade chord at the hub}
  chord_tip: {value: 0.065, unit: m, meaning: blade chord at the tip (linear taper)}
  theta_tip: {value: 0.215, unit: rad, meaning: blade pitch at the tip; pitch(r) = atan(R tan(theta_tip) / r) (ideal-twist helix)}
  cl_alpha: {value: 5.7, unit: 1/rad, meaning: lift-curve slope of the blade section}
  alpha_0: {value: -0.035, unit: rad, meaning: zero-lift angle of attack}
  cl_max: {value: 1.25, unit: "1", meaning: maximum lift coefficient (stall plateau)}
  cd_0: {value: 0.020, unit: "1", meaning: profile drag coefficient at Re_ref}
  k_cd: {value: 0.025, unit: "1", meaning: lift-dependent drag, cd = cd_0 (Re/Re_ref)^-0.2 + k_cd cl^2}
  re_ref: {value: 5.0e+5, unit: "1", meaning: reference chord Reynolds number of cd_0}
  nu_air: {value: 1.5e-5, unit: m^2/s, meaning: kinematic viscosity of air}
  rho_air: {value: 1.204, unit: kg/m^3, meaning: air density at the fan}
  area_ratio: {value: 1.0, unit: "1", meaning: duct exit / fan disc area S3/S2 of eq. (7)}
  I_fan: {value: 0.55, unit: kg.m^2, meaning: fan rotor inertia (about the fan shaft)}
  n_elements: {value: 40.0, unit: "1", meaning: blade elements of the BET integration}
  speed_max: {value: 500.0, unit: rad/s, meaning: top fan speed of the precomputed coefficient map}

actuators:
  tps_min: {value: 5.0, unit: "%", meaning: throttle lower limit}
  tps_max: {value: 90.0, unit: "%", meaning: throttle upper limit}
  fuel_min: {value: 0.0011, unit: kg/s, meaning: fuel injection lower limit}
  fuel_max: {value: 0.0055, unit: kg/s, meaning: fuel injection upper limit}

integration:
  h_max: {value: 0.0033, unit: s, meaning: "largest internal step (RK4 for the slow states, exponential Euler for the manifold, Strang splitting)"}

# -- drift and faults of a real bench (neutral: the nominal plant); may follow a schedule ----
weather:
  p_amb_factor: {value: 1.0, unit: "1", meaning: "ambient pressure / ambient.p_amb (weather, altitude); acts on the engine's intake and the fan's air density"}
  T_amb_offset: {value: 0.0, unit: K, meaning: "ambient temperature - ambient.T_amb; warms the intake (T_amb and T_m) and thins the fan's air (rho ~ p / T)"}

wear:
  eta_factor: {value: 1.0, unit: "1", meaning: "indicated thermal efficiency / nominal (ring and cylinder wear, deposits, spark)"}
  friction_factor: {value: 1.0, unit: "1", meaning: "friction mean effective pressure (fmep_0, fmep_2) / nominal (bearings, piston)"}
  delivery_factor: {value: 1.0, unit: "1", meaning: "delivery ratio eta_del / nominal (crankcase compression: seals, reed valves)"}

actuator_error:
  injector_gain: {value: 1.0, unit: "1", meaning: "fuel injected / fuel commanded (injector flow drift); the ECU reports the command"}
  injector_offset: {value: 0.0, unit: kg/s, meaning: "fuel injected - gain x commanded (dead-time error), injected fuel >= 0"}
  throttle_offset: {value: 0.0, unit: "%", meaning: "throttle plate - commanded TPS (linkage or TPS calibration), plate in [0, 100] %"}
  throttle_tau: {value: 0.0, unit: s, meaning: "first-order lag of the throttle plate behind the command (0 = none)"}

sensor_error:
  thrust_gain: {value: 1.0, unit: "1", meaning: "force meter reading / true thrust (load-cell calibration)"}
  thrust_bias: {value: 0.0, unit: N, meaning: "force meter reading at zero thrust (zero drift)"}
  lambda_gain: {value: 1.0, unit: "1", meaning: "lambda sensor reading / true lambda (sensor ageing)"}
  lambda_bias: {value: 0.0, unit: "1", meaning: "lambda sensor offset (reading - gain x true lambda)"}
