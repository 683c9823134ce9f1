"""Reading a mill's historian export: CSV or Parquet, a file or a directory, streamed.

:class:`HistorianSpec` says where each schema signal is in the file (``columns``) and by
what factor the file's values become schema units (``units``: 1000 for a force logged in
MN, 0.001 for a tilt in µm); :func:`iter_chunks` reads the files in bounded chunks and
yields frames with canonical column names, in physical units, plus the file index and row
of every sample so that findings can point at the source.

Errors a user can cause (a missing file, an empty or truncated file, a wrong separator, a
column that is not there) raise :class:`DataError` with the file, the column and the config
key to change.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from flatness.params import Params
from flatness.schema import ACTUAL_SUFFIX, ConfigError, signal_of_column
from flatness.stand import STRIP_WIDTH, Stand, paper

PARQUET_SUFFIXES = (".parquet", ".pq")
CSV_SUFFIXES = (".csv", ".txt", ".csv.gz")
FORMATS = ("auto", "csv", "parquet")
LAYOUTS = ("wide", "long")
TIME = "time_s"


class DataError(ValueError):
    """The user's data cannot be read or fails validation; the message says what to change."""


def required_signals(stand: Stand) -> tuple[str, ...]:
    """What every log of ``stand`` must have: the coil, the time and the stand's signals;
    on a measuring roll the strip's width too (which zones each sample's strip covers)."""
    width = (STRIP_WIDTH,) if stand.partial else ()
    signals = (*stand.flatness_names, *stand.action_names, *stand.disturbance_names)
    return ("coil_id", TIME, *signals, *width)


def optional_signals(stand: Stand) -> tuple[str, ...]:
    """What a log of ``stand`` may have: the sample index and the actual positions."""
    return ("step", *stand.actual_names)


def is_optional(name: str) -> bool:
    return name == "step" or name.endswith(ACTUAL_SUFFIX)


@dataclass
class HistorianSpec(Params):
    """Where the signals are in the user's files and in what units.

    ``columns`` maps a signal's name (``coil_id``, ``time_s``, ``step``, the stand's
    flatness zones, actuators and measured disturbances, optionally the ``<actuator>_actual``
    positions) to the file's column name; a signal not named is looked for under its own
    name (:meth:`for_stand` fills them in). An optional signal under its own name is read
    where the file has that column and is absent where it has not; one mapped to another
    name must be there; ``None`` leaves it unread. ``units`` maps a signal's name to the
    factor that turns the file's value into the stand's unit (``time_s``: seconds per file
    unit; a datetime column needs none; 1 where not named). Actual positions use their
    actuator's factor. A zone that reports tension stress (:class:`flatness.stand.Zone`) is
    converted to I after its factor (kN/mm2, say, to N/mm2 with 1000).

    ``layout``: ``wide``, one column per flatness zone, or ``long``, one row per zone and
    sample: ``zone_column`` names each row's zone (the zone's name, or what
    ``columns.<zone>`` maps it to, e.g. ``data.columns.flatness_1=DS_EDGE``), ``value_column``
    holds its flatness, and the other columns repeat the sample's values (read from its
    first row). A sample is the consecutive rows of one coil and time.
    """

    columns: dict[str, str | None] = field(default_factory=dict)
    units: dict[str, float] = field(default_factory=dict)
    layout: str = "wide"
    zone_column: str = "zone"
    value_column: str = "flatness"
    format: str = "auto"
    csv_sep: str = ","
    csv_decimal: str = "."
    csv_encoding: str = "utf-8"
    chunk_rows: int = 250_000
    zones: tuple[str, ...] = ()  # the stand's flatness zones (for_stand), not a config key
    zone_to_i: tuple[float, ...] = ()  # each zone's factor to I (Zone.to_i), likewise

    def check_values(self, key: str) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"{key}.layout must be one of {LAYOUTS}, got {self.layout!r}")
        if not isinstance(self.columns, dict) or not isinstance(self.units, dict):
            raise ConfigError(f"{key}.columns and {key}.units must map signal names")
        for name, factor in self.units.items():
            if isinstance(factor, bool) or not isinstance(factor, int | float) or not factor > 0:
                raise ConfigError(f"{key}.units.{name} must be a number > 0, got {factor!r}")
        if self.format not in FORMATS:
            raise ConfigError(f"{key}.format must be one of {FORMATS}, got {self.format!r}")
        if self.chunk_rows < 1000:
            raise ConfigError(f"{key}.chunk_rows must be >= 1000, got {self.chunk_rows}")
        if self.csv_sep == self.csv_decimal:
            raise ConfigError(f"{key}.csv_sep and {key}.csv_decimal must differ")

    def for_stand(self, stand: Stand | None = None, key: str = "data") -> HistorianSpec:
        """This spec with every signal of ``stand`` (default the paper's) not named in
        ``columns`` under its own name, checked against the stand: a name that is not one
        of its signals, or a required signal left unread, raises :class:`ConfigError`
        naming the key and the stand."""
        stand = paper() if stand is None else stand
        required, optional = required_signals(stand), optional_signals(stand)
        for name in self.columns:
            if name not in required and name not in optional:
                raise ConfigError(
                    f"{key}.columns.{name}: not a signal of stand {stand.name!r}; use one of "
                    f"{', '.join(required + optional)}"
                )
        columns = {n: self.columns.get(n, n) for n in (*required, *optional)}
        for name in required:
            if not columns[name]:
                raise ConfigError(
                    f"{key}.columns.{name} must name the file's column for {name} (a signal "
                    f"of stand {stand.name!r}, required)"
                )
        with_unit = (TIME, *stand.signals, *((STRIP_WIDTH,) if stand.partial else ()))
        for name in self.units:
            if name not in with_unit:
                raise ConfigError(
                    f"{key}.units.{name}: not a signal of stand {stand.name!r} with a unit; "
                    f"use one of {', '.join(with_unit)}"
                )
        to_i = tuple(z.to_i for z in stand.zones)
        return dataclasses.replace(
            self, columns=columns, zones=stand.flatness_names, zone_to_i=to_i
        )

    def file_columns(self) -> dict[str, str]:
        """Signal name -> file column for every mapped signal (in the long layout a zone's
        "column" is its label in ``zone_column``)."""
        return {k: v for k, v in self.columns.items() if v}

    def zone_labels(self) -> dict[str, str]:
        """The long layout's zone labels: ``{label in zone_column: zone name}``."""
        return {str(self.columns.get(z) or z): z for z in self.zones}

    def header_columns(self) -> dict[str, str]:
        """The config key (after ``data.``) and the file column of every column the file
        must have: the mapped signals' (``columns.<signal>``), and in the long layout the
        zone and value columns in place of the zones'."""
        cols = {f"columns.{k}": v for k, v in self.file_columns().items()}
        if self.layout == "long":
            cols = {k: v for k, v in cols.items() if k[len("columns.") :] not in self.zones}
            cols.update(zone_column=self.zone_column, value_column=self.value_column)
        return cols

    def resolve(self, present: list[str], wanted: tuple[str, ...] | None = None) -> HistorianSpec:
        """This spec for a file whose header is ``present``: an optional signal under its
        own name is kept where the file has the column, else unread; one the run does not
        use (not in ``wanted``, default every one) is unread. Explicit mappings are kept as
        given (a missing column is then an error when the file is read)."""
        columns = dict(self.columns)
        for name in [n for n in columns if is_optional(n)]:
            unused = wanted is not None and name not in wanted
            if unused or (columns.get(name) == name and name not in present):
                columns[name] = None
        return dataclasses.replace(self, columns=columns)

    def factor(self, name: str) -> float:
        """What a value of the column ``name`` is multiplied by on reading: ``units``' factor
        and, for a zone that reports tension stress, its conversion to I."""
        if name == "step":
            return 1.0
        factor = float(self.units.get(signal_of_column(name), 1.0))
        if name in self.zones and self.zone_to_i:
            factor *= self.zone_to_i[self.zones.index(name)]
        return factor


def list_files(path: str | Path, fmt: str = "auto") -> list[Path]:
    """The files to read: ``path`` itself, or the CSV / Parquet files in a directory,
    sorted by file name (Python's string order, the same on every platform: ``day10``
    before ``day2``, upper case before lower case). They are read in that order, so name
    them so that name order is time order (ISO dates do); the validation report warns when
    a file starts before the one read before it ends."""
    p = Path(path).expanduser()
    if not p.exists():
        raise DataError(f"data.path: {p} does not exist; give a CSV or Parquet file or a directory")
    if p.is_file():
        return [p]
    suffixes = {"csv": CSV_SUFFIXES, "parquet": PARQUET_SUFFIXES}.get(
        fmt, CSV_SUFFIXES + PARQUET_SUFFIXES
    )
    files = sorted(
        (f for f in p.iterdir() if f.is_file() and f.name.lower().endswith(suffixes)),
        key=lambda f: f.name,
    )
    if not files:
        raise DataError(f"data.path: the directory {p} holds no {' / '.join(suffixes)} file")
    return files


def file_format(path: Path, fmt: str) -> str:
    if fmt != "auto":
        return fmt
    name = path.name.lower()
    if name.endswith(PARQUET_SUFFIXES):
        return "parquet"
    if name.endswith(CSV_SUFFIXES):
        return "csv"
    raise DataError(f"{path}: cannot tell CSV from Parquet by the name; set data.format")


def file_header(path: Path, spec: HistorianSpec) -> list[str]:
    """The column names of one file (its header, or its Parquet schema)."""
    if file_format(path, spec.format) == "parquet":
        try:
            return list(pq.read_schema(path).names)
        except (pa.ArrowException, OSError) as err:
            raise DataError(
                f"{path}: cannot read as Parquet ({err}); is the file complete?"
            ) from None
    return [str(c) for c in _csv_header(path, spec)]


def _csv_header(path: Path, spec: HistorianSpec) -> pd.Index:
    opts = {"sep": spec.csv_sep, "decimal": spec.csv_decimal, "encoding": spec.csv_encoding}
    try:
        return pd.read_csv(path, nrows=0, **opts).columns
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: the file is empty (no header, no rows)") from None
    except (UnicodeDecodeError, pd.errors.ParserError, OSError) as err:
        raise DataError(f"{path}: cannot read as CSV ({err}); check data.csv_*") from None


def check_header(path: Path, present: list[str], spec: HistorianSpec) -> None:
    """Raise :class:`DataError` naming the config keys whose columns ``present`` lacks."""
    is_csv = file_format(path, spec.format) != "parquet"
    missing = {k: v for k, v in spec.header_columns().items() if v not in present}
    if not missing:
        return
    hint = ""
    if is_csv and len(present) == 1:
        for sep in (";", "\t", "|", ","):
            if sep != spec.csv_sep and sep in present[0]:
                hint = (
                    f" The header is one column holding {sep!r}: set data.csv_sep to {sep!r}"
                    f' (on the command line: "data.csv_sep={sep!r}").'
                )
                break
    lines = ", ".join(f"data.{k} (looked for {v!r})" for k, v in missing.items())
    shown = ", ".join(repr(c) for c in present[:20])
    raise DataError(
        f"{path}: missing column(s) for {lines}. The file has {shown}"
        f"{' ...' if len(present) > 20 else ''}. Map them with data.columns.<signal>=<column>."
        + hint
    )


def _read_parquet(path: Path, spec: HistorianSpec) -> Iterator[pd.DataFrame]:
    try:
        pf = pq.ParquetFile(path, pre_buffer=False, buffer_size=1 << 23)  # memory flat in file size
        names = pf.schema_arrow.names
    except (pa.ArrowException, OSError) as err:
        raise DataError(f"{path}: cannot read as Parquet ({err}); is the file complete?") from None
    check_header(path, names, spec)
    wanted = list(dict.fromkeys(spec.header_columns().values()))
    try:
        for batch in pf.iter_batches(batch_size=spec.chunk_rows, columns=wanted):
            yield _batch_frame(batch)
    except (pa.ArrowException, OSError) as err:
        raise DataError(f"{path}: Parquet data is damaged ({err}); re-export the file") from None


def _batch_frame(batch: pa.RecordBatch) -> pd.DataFrame:
    """A record batch as a DataFrame; numeric columns without nulls are not copied."""
    cols = {}
    for name, arr in zip(batch.schema.names, batch.columns, strict=True):
        if pa.types.is_floating(arr.type) or (pa.types.is_integer(arr.type) and not arr.null_count):
            cols[name] = arr.to_numpy(zero_copy_only=False)
        else:
            cols[name] = arr.to_pandas()
    return pd.DataFrame(cols, copy=False)


def _read_csv(path: Path, spec: HistorianSpec) -> Iterator[pd.DataFrame]:
    opts = {"sep": spec.csv_sep, "decimal": spec.csv_decimal, "encoding": spec.csv_encoding}
    check_header(path, [str(c) for c in _csv_header(path, spec)], spec)
    wanted = list(dict.fromkeys(spec.header_columns().values()))
    try:
        yield from pd.read_csv(path, usecols=wanted, chunksize=spec.chunk_rows, **opts)
    except (UnicodeDecodeError, pd.errors.ParserError, ValueError) as err:
        raise DataError(f"{path}: malformed CSV ({err}); check data.csv_* and the rows") from None


@dataclass
class RawChunk:
    """Canonical columns of one chunk, before validation.

    ``numeric`` holds arrays in schema units (float32 signals, float64 time and step;
    NaN where the file had none or a value that is not a number); ``bad_text`` marks the
    entries that were text, not numbers; ``coil`` the coil ids as read; ``file`` and
    ``row`` where each sample came from; ``time_raw`` the time column as the file wrote
    it (for the report); ``decimal`` the decimal mark a CSV file was read with (None for
    Parquet).
    """

    coil: np.ndarray
    numeric: dict[str, np.ndarray]
    bad_text: dict[str, np.ndarray]
    text: dict[str, np.ndarray]  # the file's values, only for columns with bad text
    file: np.ndarray
    row: np.ndarray
    time_raw: np.ndarray | None = None
    time_is_datetime: bool = False
    decimal: str | None = None

    def __len__(self) -> int:
        return len(self.row)


def _to_seconds(
    col: pd.Series, factor: float, decimal: str = "."
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Seconds (NaN where missing), where the value was unreadable, and whether the column
    holds datetimes (native, or text such as ISO 8601; offsets are converted to UTC)."""
    if pd.api.types.is_datetime64_any_dtype(col):
        ns = col.to_numpy("datetime64[ns]").astype("int64").astype(np.float64)
        out = ns / 1e9
        out[col.isna().to_numpy()] = np.nan
        return out, np.zeros(len(col), dtype=bool), True
    if not pd.api.types.is_numeric_dtype(col):
        head = col.dropna().head(1000)
        looks_numeric = len(head) and (
            pd.to_numeric(_point_decimal(head, decimal), errors="coerce").notna().mean() > 0.5
        )
        if not looks_numeric:  # mostly text: timestamps as strings
            parsed = pd.to_datetime(col, errors="coerce", format="mixed", utc=True)
            ok = parsed.notna().to_numpy()
            secs = parsed.to_numpy("datetime64[ns]").astype("int64").astype(np.float64) / 1e9
            secs[~ok] = np.nan
            return secs, ~ok & col.notna().to_numpy(), True
    values, bad = _to_float(col, factor, np.float64, decimal)
    return values, bad, False


def _point_decimal(col: pd.Series, decimal: str) -> pd.Series:
    """Text numbers written with ``decimal`` as the decimal mark, rewritten with a point.

    The CSV reader applies ``data.csv_decimal`` only to columns that are numbers
    throughout; a column with one text cell stays text, its numbers as written.
    """
    if decimal == ".":
        return col
    return col.astype("string").str.replace(decimal, ".", regex=False)


def _to_float(
    col: pd.Series, factor: float, dtype: type = np.float32, decimal: str = "."
) -> tuple[np.ndarray, np.ndarray]:
    """Values as ``dtype`` times ``factor`` (NaN where missing) and where they were text."""
    bad = np.zeros(len(col), dtype=bool)
    if col.dtype.kind == "f":  # plain numpy floats: no copy when the dtype matches
        values = col.to_numpy(dtype=dtype, copy=False)
    elif pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        values = col.to_numpy(dtype=dtype, na_value=np.nan)
    else:
        num = pd.to_numeric(_point_decimal(col, decimal), errors="coerce")
        bad = (num.isna() & col.notna()).to_numpy()
        values = num.to_numpy(dtype=dtype, na_value=np.nan)
    return (values * dtype(factor) if factor != 1 else values), bad


def iter_chunks(files: list[Path], spec: HistorianSpec) -> Iterator[RawChunk]:
    """Stream the files, in the given order, as :class:`RawChunk` s of at most
    ``spec.chunk_rows`` rows."""
    cols = spec.file_columns()
    for index, path in enumerate(files):
        is_csv = file_format(path, spec.format) != "parquet"
        reader = _read_csv if is_csv else _read_parquet
        decimal = spec.csv_decimal if is_csv else "."
        row0 = 0
        frames = _numbered(reader(path, spec))
        if spec.layout == "long":
            frames = _widened(frames, spec, path)
        for frame, rows in frames:
            n = len(frame)
            numeric, bad_text, text = {}, {}, {}
            is_datetime = False
            for name, col in cols.items():
                if name == "coil_id":
                    continue
                if name == TIME:
                    numeric[name], bad_text[name], is_datetime = _to_seconds(
                        frame[col], spec.factor(name), decimal
                    )
                else:
                    dtype = np.float64 if name == "step" else np.float32
                    numeric[name], bad_text[name] = _to_float(
                        frame[col], spec.factor(name), dtype, decimal
                    )
                if bad_text[name].any():
                    text[name] = frame[col].to_numpy()
            yield RawChunk(
                coil=frame[cols["coil_id"]].to_numpy(),
                numeric=numeric,
                bad_text=bad_text,
                text=text,
                file=np.full(n, index, dtype=np.int32),
                row=rows,
                time_raw=frame[cols[TIME]].to_numpy(),
                time_is_datetime=is_datetime,
                decimal=decimal if is_csv else None,
            )
            row0 += n
        if row0 == 0:
            raise DataError(f"{path}: the file has a header but no rows")


def _numbered(frames: Iterator[pd.DataFrame]) -> Iterator[tuple[pd.DataFrame, np.ndarray]]:
    """Each frame with the file rows (0-based, after the header) its rows came from."""
    row0 = 0
    for frame in frames:
        yield frame, np.arange(row0, row0 + len(frame), dtype=np.int64)
        row0 += len(frame)


def _widened(
    frames: Iterator[tuple[pd.DataFrame, np.ndarray]], spec: HistorianSpec, path: Path
) -> Iterator[tuple[pd.DataFrame, np.ndarray]]:
    """A long layout's frames as wide ones: one row per sample (the consecutive rows of one
    coil and time), a column per zone label holding its flatness, the other columns from the
    sample's first row, whose file row it keeps. A sample cut by a chunk's end waits for the
    next chunk. A label that is no zone, or a zone twice in one sample, raises
    :class:`DataError` naming the file and the row."""
    labels = spec.zone_labels()
    coil, time = spec.columns["coil_id"], spec.columns[TIME]
    carry: tuple[pd.DataFrame, np.ndarray] | None = None
    for frame, rows in frames:
        if carry is not None:
            frame = pd.concat([carry[0], frame], ignore_index=True)
            rows = np.concatenate([carry[1], rows])
        frame = frame.reset_index(drop=True)
        new = np.ones(len(frame), dtype=bool)
        same_coil = frame[coil].to_numpy()[1:] == frame[coil].to_numpy()[:-1]
        new[1:] = ~(same_coil & (frame[time].to_numpy()[1:] == frame[time].to_numpy()[:-1]))
        starts = np.flatnonzero(new)
        last = starts[-1] if len(starts) else len(frame)
        carry = (frame.iloc[last:], rows[last:])
        if last:
            yield _pivot(frame.iloc[:last], rows[:last], new[:last], labels, spec, path)
    if carry is not None and len(carry[0]):
        new = np.zeros(len(carry[0]), dtype=bool)
        new[0] = True
        yield _pivot(carry[0], carry[1], new, labels, spec, path)


def _pivot(frame, rows, new, labels, spec, path) -> tuple[pd.DataFrame, np.ndarray]:
    """One frame of whole samples (``new``: a sample's first row) in the wide layout."""
    gid = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    label = frame[spec.zone_column].astype(str).to_numpy()
    unknown = ~np.isin(label, list(labels))
    if unknown.any():
        i = int(np.flatnonzero(unknown)[0])
        raise DataError(
            f"{path} row {rows[i]}: zone {label[i]!r} in column {spec.zone_column!r} is no zone "
            f"of the stand ({', '.join(labels.values())}); map a zone to its label with "
            f"data.columns.<zone>=<label>"
        )
    wide = frame.iloc[first].drop(columns=[spec.zone_column, spec.value_column])
    wide = wide.reset_index(drop=True)
    value = frame[spec.value_column].to_numpy()
    for text in labels:
        at = np.flatnonzero(label == text)
        counts = np.bincount(gid[at], minlength=len(first))
        if len(at) and counts.max() > 1:
            twice = at[gid[at] == int(counts.argmax())][1]
            raise DataError(
                f"{path} row {rows[twice]}: zone {text!r} twice in one sample (coil and time); "
                "each sample holds each zone once"
            )
        col = np.full(len(first), np.nan, dtype=value.dtype if value.dtype == object else float)
        col[gid[at]] = value[at]
        wide[text] = col  # a zone the sample lacks: NaN, a finding of validation
    return wide, rows[first]
