# A measuring roll: 26 zones of 52 mm across a 1352 mm roll, at fixed places on it (mm from the
# mill's centre line). A strip narrower than the roll leaves the outer zones uncovered, coil by
# coil: the twin's coils of 1000-1400 mm (data.mill.width_range_mm) cover 18 to all 26 of them;
# a zone off the strip has no reading (NaN in the log), is masked (its coverage) and never read
# as flatness. The log must carry the strip's width, width_mm. The zones' places across the
# strip (their groups, the report's maps) are stated at the nominal width. Actuators: work-roll
# and intermediate-roll bending and tilting as the paper's stand (paper.yaml), the rolling force
# owned by gauge control (a measured disturbance), as agc.yaml.
name: measuring_roll
nominal_width_mm: 1200.0
zones:
  zone_01: {position_mm: -650.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_02: {position_mm: -598.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_03: {position_mm: -546.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_04: {position_mm: -494.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_05: {position_mm: -442.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_06: {position_mm: -390.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_07: {position_mm: -338.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_08: {position_mm: -286.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_09: {position_mm: -234.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_10: {position_mm: -182.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_11: {position_mm: -130.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_12: {position_mm: -78.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_13: {position_mm: -26.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_14: {position_mm: 26.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_15: {position_mm: 78.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_16: {position_mm: 130.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_17: {position_mm: 182.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_18: {position_mm: 234.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_19: {position_mm: 286.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_20: {position_mm: 338.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_21: {position_mm: 390.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_22: {position_mm: 442.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_23: {position_mm: 494.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_24: {position_mm: 546.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_25: {position_mm: 598.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
  zone_26: {position_mm: 650.0, span_mm: 52.0, unit: I, low: -30.0, high: 30.0}
actuators:
  wr_bending_kN: {unit: kN, low: 65.0, high: 104.0, rate_limit: 40.0, reference: 84.5, description: work-roll bending force, label: WR bending}
  ir_bending_kN: {unit: kN, low: 77.0, high: 180.0, rate_limit: 60.0, reference: 128.5, description: intermediate-roll bending force, label: IR bending}
  roll_tilt_mm: {unit: mm, low: -0.01, high: 0.18, rate_limit: 0.1, reference: 0.085, description: roll-gap tilting (drive side open > 0), label: tilting}
disturbances:
  rolling_force_kN: {unit: kN, low: 7056.0, high: 7448.0, rate_limit: 500.0, reference: 7252.0, description: rolling force (gauge control), label: rolling force}
target: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
