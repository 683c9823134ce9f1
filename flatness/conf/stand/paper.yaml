# The paper's stand (Deng et al. 2023, Table 1): flatness at four reference points across the
# width, in I-units (1 I = 1e-5 relative elongation difference; positive: long fibre, wave;
# negative: short fibre, tight), and four actuators, all moved by the flatness controller.
# The one home of what the stand has (flatness/stand.py): the names of the log's columns, the
# sensors' positions, the actuators' bounds, rate limits and operating point, the target.
# Override a value by its key, e.g. stand.actuators.rolling_force_kN.low=7000, or a range by
# the signal's name, bounds.rolling_force_kN=[7000,7600].
name: paper
# controlled: the flatness zones, position across the normalised width (-1 drive side, +1
# operator side; the positions avoid the zeros of the quartic shape component, so that the
# four components the simulator has are observable); low / high: the plausible range
zones:
  flatness_1: {position: -0.9, unit: I, low: -4.5, high: 21.0, description: flatness at reference point 1 (drive-side edge)}
  flatness_2: {position: -0.6, unit: I, low: -10.0, high: 15.0, description: flatness at reference point 2 (drive-side quarter)}
  flatness_3: {position: 0.6, unit: I, low: -10.0, high: 7.5, description: flatness at reference point 3 (operator-side quarter)}
  flatness_4: {position: 0.9, unit: I, low: -20.0, high: 0.5, description: flatness at reference point 4 (operator-side edge)}
# manipulated: low / high the range a policy may command (Table 1), rate_limit per second,
# reference the operating point (the presets' centre and the simulator's linearisation);
# label: a short name for figures
actuators:
  rolling_force_kN: {unit: kN, low: 7056.0, high: 7448.0, rate_limit: 500.0, reference: 7252.0, description: rolling force, label: rolling force}
  wr_bending_kN: {unit: kN, low: 65.0, high: 104.0, rate_limit: 40.0, reference: 84.5, description: work-roll bending force, label: WR bending}
  ir_bending_kN: {unit: kN, low: 77.0, high: 180.0, rate_limit: 60.0, reference: 128.5, description: intermediate-roll bending force, label: IR bending}
  roll_tilt_mm: {unit: mm, low: -0.01, high: 0.18, rate_limit: 0.1, reference: 0.085, description: roll-gap tilting (drive side open > 0), label: tilting}
# measured disturbances: logged and fed forward, never moved
disturbances: {}
# [I] the flatness target at each zone: zero is the paper's goal (its Eq. 9)
target: [0.0, 0.0, 0.0, 0.0]
