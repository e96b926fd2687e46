"""Read a finished (or interrupted) RUN_DIR back as tables: :func:`load_run`.

>>> run = load_run("runs/demo")                       # doctest: +SKIP
>>> run["poses"][["frame", "x", "y", "rotation_deg"]]   # a pandas DataFrame when pandas is installed
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

from . import files
from .errors import InputError

__all__ = ["RUN_TABLES", "load_run", "read_run_table"]

#: The per-frame tables of a RUN_DIR and the columns each must have (the README's RUN_DIR contract).
RUN_TABLES = {
    "poses": ("frame", "x", "y", "rotation_deg", "scale"),
    "nodes": ("frame", "node", "x", "y"),
    "tractions": ("frame", "element", "local", "x", "y", "tx", "ty"),
    "fiducials": ("frame", "id", "x", "y"),
    "contour": ("frame", "point", "x", "y"),
    "forces": ("frame", "region", "fx", "fy", "moment"),
}
_OPTIONAL = ("forces", "fiducials", "tractions")


def read_run_table(run_dir: str | Path, name: str) -> dict[str, np.ndarray] | None:
    """One table of RUN_DIR as a dict of column arrays (None when an optional table is absent)."""
    run_dir = Path(run_dir)
    path = run_dir / f"{name}.csv"
    if not path.is_file():
        if name in _OPTIONAL:
            return None
        raise InputError(f"{run_dir}: no {name}.csv; is this a RUN_DIR of `bemtrack track`?")
    table = files.read_csv_columns(path, RUN_TABLES[name])
    rows = len(next(iter(table.values()))) if table else 0
    if rows and table["frame"].dtype.kind not in "iu":
        # skipped frames leave empty pose cells; frames themselves must be integers
        try:
            table["frame"] = table["frame"].astype(np.float64).astype(np.int64)
        except ValueError:
            raise InputError(f"{path}: column frame must hold frame numbers") from None
    return table


def load_run(run_dir: str | Path, *, as_pandas: bool | None = None) -> dict[str, Any]:
    """The tables of a RUN_DIR written by ``bemtrack track``.

    Parameters
    ----------
    run_dir : path
        The run folder.
    as_pandas : bool, optional
        ``True``: pandas DataFrames (ImportError when pandas is missing); ``False``: dicts of
        numpy arrays keyed by column; default: DataFrames when pandas is importable.

    Returns
    -------
    dict
        ``poses``, ``nodes``, ``contour`` always; ``tractions``, ``fiducials``, ``forces`` when the
        run has them (else None); ``run``: the parsed ``run.json`` (or None).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder")
    if as_pandas is None:
        as_pandas = importlib.util.find_spec("pandas") is not None
    tables: dict[str, Any] = {name: read_run_table(run_dir, name) for name in RUN_TABLES}
    if as_pandas:
        import pandas as pd
        tables = {name: None if table is None else pd.DataFrame(table)
                  for name, table in tables.items()}
    run_json = run_dir / "run.json"
    tables["run"] = files.read_json(run_json) if run_json.is_file() else None
    return tables
