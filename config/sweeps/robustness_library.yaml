# The robustness campaign on the scenario library (config/scenarios, dfls_ros/plant/drift.py):
# 5 controllers x 20 scenarios (nominal + the 19 drift and fault scenarios, some scheduled
# during the run) x 10 seeds = 1000 runs of the take-off preparation profile. Run from the
# repository root:
#   dfls-sweep config/sweeps/robustness_library.yaml --out sweeps/robustness_library
# (config/sweeps/robustness.yaml is the campaign of docs/sweep_report.md: the same controllers
# over 24 plant-parameter mismatch files, config/sweeps/plant_*.yaml)
name: robustness_library
profiles: [takeoff_preparation]
controllers: [ampc, ampc-adaptive, ampc-noest, ampc-paper, linear-mpc]
seeds: 10
scenarios: library
