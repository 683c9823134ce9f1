# A wide shapemeter: a measuring roll of 24 zones across the width, work-roll and
# intermediate-roll bending, tilting and 8 spray zones of the work rolls' cooling (local
# actuators: more coolant in a zone, shorter fibres there), the rolling force owned by gauge
# control (a measured disturbance). The bending, tilting and force values as the paper's
# stand (paper.yaml); the simulated twin's spray physics: data.mill.spray_* (docs/simulator.md).
name: wide
# controlled: 24 zones of equal width, centred at -1 + (2k + 1) / 24
zones:
  zone_01: {position: -0.9583, unit: I, low: -30.0, high: 30.0}
  zone_02: {position: -0.8750, unit: I, low: -30.0, high: 30.0}
  zone_03: {position: -0.7917, unit: I, low: -30.0, high: 30.0}
  zone_04: {position: -0.7083, unit: I, low: -30.0, high: 30.0}
  zone_05: {position: -0.6250, unit: I, low: -30.0, high: 30.0}
  zone_06: {position: -0.5417, unit: I, low: -30.0, high: 30.0}
  zone_07: {position: -0.4583, unit: I, low: -30.0, high: 30.0}
  zone_08: {position: -0.3750, unit: I, low: -30.0, high: 30.0}
  zone_09: {position: -0.2917, unit: I, low: -30.0, high: 30.0}
  zone_10: {position: -0.2083, unit: I, low: -30.0, high: 30.0}
  zone_11: {position: -0.1250, unit: I, low: -30.0, high: 30.0}
  zone_12: {position: -0.0417, unit: I, low: -30.0, high: 30.0}
  zone_13: {position: 0.0417, unit: I, low: -30.0, high: 30.0}
  zone_14: {position: 0.1250, unit: I, low: -30.0, high: 30.0}
  zone_15: {position: 0.2083, unit: I, low: -30.0, high: 30.0}
  zone_16: {position: 0.2917, unit: I, low: -30.0, high: 30.0}
  zone_17: {position: 0.3750, unit: I, low: -30.0, high: 30.0}
  zone_18: {position: 0.4583, unit: I, low: -30.0, high: 30.0}
  zone_19: {position: 0.5417, unit: I, low: -30.0, high: 30.0}
  zone_20: {position: 0.6250, unit: I, low: -30.0, high: 30.0}
  zone_21: {position: 0.7083, unit: I, low: -30.0, high: 30.0}
  zone_22: {position: 0.7917, unit: I, low: -30.0, high: 30.0}
  zone_23: {position: 0.8750, unit: I, low: -30.0, high: 30.0}
  zone_24: {position: 0.9583, unit: I, low: -30.0, high: 30.0}
actuators:
  wr_bending_kN: {unit: kN, low: 65.0, high: 104.0, rate_limit: 40.0, reference: 84.5, description: work-roll bending force, label: WR bending}
  ir_bending_kN: {unit: kN, low: 77.0, high: 180.0, rate_limit: 60.0, reference: 128.5, description: intermediate-roll bending force, label: IR bending}
  roll_tilt_mm: {unit: mm, low: -0.01, high: 0.18, rate_limit: 0.1, reference: 0.085, description: roll-gap tilting (drive side open > 0), label: tilting}
# spray zones: coolant flow in % of the zone's full flow; position: the zone's centre
  spray_1: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: -0.875, description: spray zone 1 coolant flow, label: spray 1}
  spray_2: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: -0.625, description: spray zone 2 coolant flow, label: spray 2}
  spray_3: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: -0.375, description: spray zone 3 coolant flow, label: spray 3}
  spray_4: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: -0.125, description: spray zone 4 coolant flow, label: spray 4}
  spray_5: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: 0.125, description: spray zone 5 coolant flow, label: spray 5}
  spray_6: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: 0.375, description: spray zone 6 coolant flow, label: spray 6}
  spray_7: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: 0.625, description: spray zone 7 coolant flow, label: spray 7}
  spray_8: {unit: '%', low: 0.0, high: 100.0, rate_limit: 20.0, reference: 50.0, position: 0.875, description: spray zone 8 coolant flow, label: spray 8}
disturbances:
  rolling_force_kN: {unit: kN, low: 7056.0, high: 7448.0, rate_limit: 500.0, reference: 7252.0, description: rolling force (gauge control), label: rolling force}
target: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
