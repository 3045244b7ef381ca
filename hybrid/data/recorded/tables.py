"""Reading a recording's tables: ``read_table`` wraps ``pandas.read_csv`` with explicit dtypes and turns every
problem into a ``ValueError`` (or ``FileNotFoundError``) that names the file, the row or column and what was
expected. Rows are numbered from 0 in messages; the line number counts the header (``row_location``)."""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np


class Column(NamedTuple):
    """One column a reader expects: its name, ``kind`` (``"int"``, ``"float"`` or ``"str"``), whether it is
    required, and its unit (for messages)."""

    name: str
    kind: str
    required: bool = True
    unit: str = ""


_NUMPY_DTYPES = {"int": np.int64, "float": np.float64, "str": str}
_EXPECTED = {"int": "an integer", "float": "a number", "str": "text"}
_INTEGER = re.compile(r"^\s*[+-]?\d+\s*$")


def _normalised(name: str) -> str:
    return name.strip().lower()


def row_location(path, row: int, header: bool = True) -> str:
    """``'<file>, row r (line l)'`` for messages; rows count data rows from 0, lines count the header."""
    line = row + 2 if header else row + 1
    return f"{os.fspath(path)}, row {row} (line {line})"


def _first_bad_cell(path, frame, columns: Sequence[Column], header: bool, rename: Mapping[str, str]):
    """Locate the first cell that does not parse as its column's kind, in a table read as text."""
    for col in columns:
        file_name = rename.get(col.name, col.name)
        if col.kind == "str" or file_name not in frame:
            continue
        text = frame[file_name].astype(str)
        blank = text.str.strip() == ""
        if col.kind == "int":
            bad = ~text.str.match(_INTEGER) & ~blank
        else:
            import pandas as pd

            bad = pd.to_numeric(text.where(~blank, "0"), errors="coerce").isna()
        if col.required:
            bad = bad | blank
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            value = text.iloc[row]
            what = "an empty cell" if not value.strip() else repr(value)
            return (
                f"{row_location(path, row, header)}, column {file_name!r}: {what} is not {_EXPECTED[col.kind]}"
                + (f" [{col.unit}]" if col.unit else "")
            )
    return None


def read_table(
    path,
    columns: Sequence[Column],
    *,
    what: str,
    aliases: Mapping[str, str] | None = None,
    header: bool = True,
):
    """Read a delimited table with explicit dtypes into a ``pandas.DataFrame`` named by ``columns``.

    Args:
        path: the file.
        columns: the expected columns. With ``header=True`` they are matched by name, case-insensitively and
            through ``aliases`` (``{alternative spelling (lower case): canonical name}``), in any order; other
            columns of the file are ignored. With ``header=False`` the file is whitespace-separated and holds
            exactly these columns in this order.
        what: what the file is, for messages (``"highD tracks"``).

    Returns:
        A DataFrame with one column per expected column the file has (all required ones), named as in
        ``columns``: ``int64``, ``float64`` or text. Rows are numbered from 0 in messages; the line number
        counts the header.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is empty or has no data rows, a required column is missing, a column appears under
            two spellings, a line has too many fields, or a cell is empty (required columns) or not of its kind.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} file not found: {path}")
    if header:
        rename = _match_header(path, columns, aliases or {}, what)
        present = [c for c in columns if c.name in rename]
        read, text_read = _header_read_arguments(present, rename)
    else:
        rename = {}
        present = list(columns)
        read, text_read = _headerless_read_arguments(present)
    frame = _read_frame(path, present, header, rename, read, text_read, what)
    if header:
        frame = frame.rename(columns={v: k for k, v in rename.items()})
    if len(frame) == 0:
        if not header:
            raise ValueError(f"{path} is empty; expected rows of {what} data")
        raise ValueError(f"{path} has no data rows; expected at least one row of {what} data")
    _check_cells(path, frame, present, header, rename, text_read)
    return frame


def _match_header(path: str, columns: Sequence[Column], aliases: Mapping[str, str], what: str) -> dict:
    """``{canonical name: name in the file}`` of the expected columns the header has (case-insensitive, through
    ``aliases``); a missing required column or one under two spellings is an error."""
    import pandas as pd

    aliases = {_normalised(k): v for k, v in aliases.items()}
    by_key = {_normalised(c.name): c for c in columns}
    try:
        names = list(pd.read_csv(path, nrows=0).columns)
    except pd.errors.EmptyDataError:
        raise ValueError(f"{path} is empty; expected a header row and rows of {what} data") from None
    rename = {}
    for name in names:
        key = _normalised(str(name))
        key = _normalised(aliases.get(key, key))
        if key in by_key:
            canonical = by_key[key].name
            if canonical in rename:
                raise ValueError(f"{path}: column {canonical!r} appears twice, as {rename[canonical]!r} and {name!r}")
            rename[canonical] = name
    missing = [c.name for c in columns if c.required and c.name not in rename]
    if missing:
        hints = []
        unmatched = [str(n) for n in names if n not in rename.values()]
        for m in missing:
            close = difflib.get_close_matches(m, unmatched, n=1, cutoff=0.6)
            if close:
                hints.append(f"{m!r} (is {close[0]!r} it?)")
        hint = f"; close matches: {', '.join(hints)}" if hints else ""
        raise ValueError(
            f"{path}: missing {what} column(s) {missing}{hint}. Expected the columns "
            f"{[c.name for c in columns if c.required]}; the file has {names}"
        )
    return rename


def _header_read_arguments(present: Sequence[Column], rename: Mapping[str, str]) -> tuple[dict, dict]:
    """``pandas.read_csv`` arguments for a CSV with a header: typed, and as text (to locate a bad cell)."""
    # pyarrow would truncate 2.5 to 2 when asked for int64: integer columns are inferred and checked after
    dtype = {rename[c.name]: _NUMPY_DTYPES[c.kind] for c in present if c.kind != "int"}
    usecols = [rename[c.name] for c in present]
    read = dict(usecols=usecols, dtype=dtype, engine="pyarrow")
    text_read = dict(usecols=usecols, dtype=str, keep_default_na=False, engine="c")
    return read, text_read


def _headerless_read_arguments(present: Sequence[Column]) -> tuple[dict, dict]:
    """``pandas.read_csv`` arguments for whitespace-separated columns without a header: typed, and as text."""
    names = [c.name for c in present]
    dtype = {c.name: _NUMPY_DTYPES[c.kind] for c in present if c.kind != "int"}
    common = dict(sep=r"\s+", header=None, names=names, index_col=False, engine="c")
    return dict(common, dtype=dtype), dict(common, dtype=str, keep_default_na=False)


def _read_frame(path: str, present, header: bool, rename, read: dict, text_read: dict, what: str):
    """``pandas.read_csv(path, **read)``, its errors turned into ``ValueError``s that name the file (and the
    first bad cell, found by reading the file again as text)."""
    import pandas as pd

    try:
        return pd.read_csv(path, **read)
    except pd.errors.EmptyDataError:
        raise ValueError(f"{path} is empty; expected rows of {what} data") from None
    except pd.errors.ParserError as err:
        raise ValueError(
            f"{path}: cannot split the {what} file into {len(present)} columns ({err}); expected the columns "
            f"{[c.name for c in present]}"
        ) from None
    except (ValueError, TypeError, OverflowError) as err:
        detail = _first_bad_cell(path, pd.read_csv(path, **text_read), present, header, rename)
        raise ValueError(detail or f"{path}: cannot read the {what} file: {err}") from None


def _check_cells(path: str, frame, present: Sequence[Column], header: bool, rename, text_read: dict) -> None:
    """Integer columns as int64 (in place); an empty required cell or an infinite number is an error."""
    for col in present:
        if col.kind == "int":
            frame[col.name] = _as_integers(path, frame[col.name], col, header, text_read, rename)
            continue
        if col.kind == "str":
            continue
        values = frame[col.name].to_numpy()
        blank = np.isnan(values) if col.kind == "float" else np.zeros(len(values), bool)
        if col.required and blank.any():
            row = int(np.flatnonzero(blank)[0])
            short = "" if header else f" (the line may have fewer than {len(present)} fields)"
            raise ValueError(
                f"{row_location(path, row, header)}, column {col.name!r}: an empty cell is not "
                f"{_EXPECTED[col.kind]}{short}"
            )
        infinite = np.isinf(values) if col.kind == "float" else blank
        if infinite.any():
            row = int(np.flatnonzero(infinite)[0])
            raise ValueError(
                f"{row_location(path, row, header)}, column {col.name!r}: {values[row]} is not a finite number"
            )


def _as_integers(path, series, col: Column, header: bool, text_read: dict, rename: Mapping[str, str]) -> np.ndarray:
    """An integer column read with inferred type, as int64; empty or fractional cells are errors."""
    import pandas as pd

    kind = series.dtype.kind
    if kind in "iu":
        return series.to_numpy(np.int64)
    if kind == "f":
        values = series.to_numpy()
        bad = ~np.isfinite(values) | (values != np.round(values))
        if not bad.any():
            return values.astype(np.int64)
        row = int(np.flatnonzero(bad)[0])
        what = "an empty cell" if np.isnan(values[row]) else repr(values[row])
        raise ValueError(f"{row_location(path, row, header)}, column {col.name!r}: {what} is not an integer")
    detail = _first_bad_cell(path, pd.read_csv(path, **text_read), [col], header, rename)
    raise ValueError(detail or f"{path}, column {col.name!r}: expected integers, got {series.dtype}")
