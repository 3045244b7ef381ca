"""What the study's figure functions share: checks of the tables they take, closing the figures a failed call
opened, figure-or-file, a grid of panels, category order and colours."""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from hybrid.study.figures.style import save_figure


def check_table(table, name: str, columns: Sequence[str] = (), *, what: str = "") -> pd.DataFrame:
    """``table`` as a non-empty DataFrame holding ``columns``, or a ``TypeError``/``ValueError`` naming ``name``."""
    source = f" (the table {what} returns)" if what else ""
    if not isinstance(table, pd.DataFrame):
        raise TypeError(f"{name} must be a pandas DataFrame{source}, got {type(table).__name__}")
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise ValueError(f"{name} lacks the column {missing[0]!r}{source}; it has {list(map(str, table.columns))}")
    if table.empty:
        raise ValueError(f"{name} is empty: it needs at least one row{source}")
    return table


def check_tables(tables, name: str, columns: Sequence[str] = (), *, what: str = "") -> dict[str, pd.DataFrame]:
    """A non-empty ``{model: DataFrame}`` mapping, each table checked as in ``check_table``."""
    if not isinstance(tables, Mapping):
        raise TypeError(f"{name} must be a dict {{model name: DataFrame}}, got {type(tables).__name__}")
    if not tables:
        raise ValueError(f"{name} is empty: it needs at least one model")
    return {str(k): check_table(v, f"{name}[{k!r}]", columns, what=what) for k, v in tables.items()}


def numeric_column(table: pd.DataFrame, column: str, name: str, *, allow_nan: bool = True) -> np.ndarray:
    try:
        values = table[column].to_numpy(dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}[{column!r}] must hold numbers, got dtype {table[column].dtype}") from err
    bad = np.isinf(values) if allow_nan else ~np.isfinite(values)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}[{column!r}] must be finite{' or NaN' if allow_nan else ''}, got {values[i]} at row {i}"
        )
    return values


def closes_on_error(function):
    """Close the figures ``function`` opened when it raises (bad input found while drawing, a failed write)."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        before = set(plt.get_fignums())
        try:
            return function(*args, **kwargs)
        except Exception:
            for number in set(plt.get_fignums()) - before:
                plt.close(number)
            raise

    return wrapper


def figure_or_file(fig, path):
    if path is None:
        return fig
    return save_figure(fig, path)


def panel_grid(n: int, max_columns: int = 3, panel=(4.2, 3.6)):
    columns = min(n, max_columns)
    rows = -(-n // columns)
    fig, axes = plt.subplots(
        rows, columns, figsize=(panel[0] * columns, panel[1] * rows), squeeze=False, layout="constrained"
    )
    flat = axes.ravel()
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def sorted_categories(values) -> list:
    unique = list(pd.unique(pd.Series(values)))
    try:
        return sorted(unique)
    except TypeError:
        return unique


def cycle_colours(n: int) -> list:
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return [cycle[i % len(cycle)] for i in range(n)]
