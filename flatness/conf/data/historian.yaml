# A mill's own historian export: a CSV or Parquet file, or a directory of them.
#   flatness-data data=historian data.path=mill_log.parquet
# Map the file's column names to the schema's (flatness/schema.py) and give unit factors
# that turn the file's values into schema units, e.g. for a force logged in MN and a tilt
# in µm:
#   data.columns.rolling_force_kN=RF_MN data.units.rolling_force_kN=1000
#   data.columns.roll_tilt_mm=TILT_UM data.units.roll_tilt_mm=0.001
# A datetime time column is parsed; a numeric one is seconds times data.units.time_s.
# Validation findings stop the run unless their policy says otherwise, e.g.
#   data.validation.policy.gap=split_coil data.validation.policy.nan=drop_rows
defaults:
  - /schema/historian@_here_
  - _self_

source: historian
path: ???
format: auto          # auto (by the file name) | csv | parquet
columns:
  coil_id: coil_id
  time_s: time_s
  flatness_1: flatness_1
  flatness_2: flatness_2
  flatness_3: flatness_3
  flatness_4: flatness_4
  rolling_force_kN: rolling_force_kN
  wr_bending_kN: wr_bending_kN
  ir_bending_kN: ir_bending_kN
  roll_tilt_mm: roll_tilt_mm
  # optional: read where the file has a column of this name (or map it to another name, or
  # null to leave it unread); the report lists the file's columns that are not read
  step: step          # the sample index within the coil (else from time_s)
  rolling_force_kN_actual: rolling_force_kN_actual  # actual positions: mdp=markov, history
  wr_bending_kN_actual: wr_bending_kN_actual
  ir_bending_kN_actual: ir_bending_kN_actual
  roll_tilt_mm_actual: roll_tilt_mm_actual
csv_sep: ","          # e.g. "data.csv_sep=';'"
csv_decimal: "."      # "data.csv_decimal=','" for a decimal comma
csv_encoding: utf-8   # e.g. cp1252 for a Windows export
# A directory's files are read in name order (name them so that it is time order).
# data.seed (the coil split; independent of the training seed) and data.split.* (train /
# val / test by coil): the defaults of flatness.cli.config.HistorianDataConfig.
# data.validation.* (thresholds, max_fix_fraction, sample_period_s, policy.<kind>): the
# defaults are in flatness/data/validate/policies.py (ValidationParams), listed in docs/data.md.
