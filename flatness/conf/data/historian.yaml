# A mill's own historian export: a CSV or Parquet file, or a directory of them.
#   flatness-data data=historian data.path=mill_log.parquet
# Map the file's column names to the stand's signals (stand=paper by default,
# flatness/conf/stand/paper.yaml) and give unit factors that turn the file's values into
# the stand's units, e.g. for a force logged in MN and a tilt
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
# data.columns.<signal>=<file column>: where the file has a signal of the stand (stand=...,
# flatness/conf/stand/): its flatness zones, actuators and measured disturbances (required),
# coil_id and time_s (required), step and the <actuator>_actual positions (optional: read
# where the file has a column of that name; null leaves one unread). A signal not named here
# is looked for under its own name; the report lists the file's columns that are not read.
columns: {}
# data.units.<signal>=<factor>: what turns the file's value into the stand's unit (1: not named)
units: {}
# wide: a column per flatness zone; long: a row per zone and sample, the zone's label in
# zone_column (its name, or data.columns.<zone>=<label>), its flatness in value_column, the
# other columns repeated on each of the sample's rows (a sample: one coil and time)
layout: wide
zone_column: zone
value_column: flatness
csv_sep: ","          # e.g. "data.csv_sep=';'"
csv_decimal: "."      # "data.csv_decimal=','" for a decimal comma
csv_encoding: utf-8   # e.g. cp1252 for a Windows export
# A directory's files are read in name order (name them so that it is time order).
# data.seed (the coil split; independent of the training seed) and data.split.* (train /
# val / test by coil): the defaults of flatness.cli.config.HistorianDataConfig.
# data.validation.* (thresholds, max_fix_fraction, sample_period_s, policy.<kind>): the
# defaults are in flatness/data/validate/policies.py (ValidationParams), listed in docs/data.md.
