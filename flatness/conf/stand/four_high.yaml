# A 4-high stand: work rolls on back-up rolls, no intermediate roll, so no intermediate-roll
# bending (the quartic shape component has no actuator); the rolling force owned by gauge
# control (AGC), a measured disturbance. Four reference points as the paper's; the bending
# and tilting actuators and the force with the paper's values (paper.yaml, Table 1).
name: four_high
zones:
  flatness_1: {position: -0.9, unit: I, low: -4.5, high: 21.0, description: flatness at reference point 1 (drive-side edge)}
  flatness_2: {position: -0.6, unit: I, low: -10.0, high: 15.0, description: flatness at reference point 2 (drive-side quarter)}
  flatness_3: {position: 0.6, unit: I, low: -10.0, high: 7.5, description: flatness at reference point 3 (operator-side quarter)}
  flatness_4: {position: 0.9, unit: I, low: -20.0, high: 0.5, description: flatness at reference point 4 (operator-side edge)}
actuators:
  wr_bending_kN: {unit: kN, low: 65.0, high: 104.0, rate_limit: 40.0, reference: 84.5, description: work-roll bending force, label: WR bending}
  roll_tilt_mm: {unit: mm, low: -0.01, high: 0.18, rate_limit: 0.1, reference: 0.085, description: roll-gap tilting (drive side open > 0), label: tilting}
disturbances:
  rolling_force_kN: {unit: kN, low: 7056.0, high: 7448.0, rate_limit: 500.0, reference: 7252.0, description: rolling force (gauge control), label: rolling force}
target: [0.0, 0.0, 0.0, 0.0]
