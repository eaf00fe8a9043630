# The plant as the paper builds it (section 2.3): "the absorbed power of the ducted fan is
# determined by calculating the engine output power from the MVEM output. BET is then used to
# calculate the thrust of an unducted fan with the same absorption power." An override file:
# `dfls-sim --plant-params config/plant_paper.yaml`. Everything else is config/plant.yaml; the
# other departures of our plant from the paper (k_f varying with delivery ratio and speed, the
# eta_i factors) are listed in docs/plant.md and kept: they calibrate the envelope.
description: the paper's thrust relation (thrust from the engine's output power, section 2.3)
thrust_model: absorbed_power
