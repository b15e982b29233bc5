"""The tables the stages and a study write for a person: `write_csv`, the one CSV writer.

robustness.csv, trajopt.csv and study.csv are all one header row of named columns and one row
per record, written atomically (`checkpoint.atomic_write_text`); a value of None is an empty
cell. The JSON files go through `checkpoint.atomic_write_json` and the figures through
`media.save_figure`, so every file a run or a study writes has one writer.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Mapping, Sequence

from gps_idg import checkpoint

__all__ = ["csv_text", "write_csv"]


def csv_text(columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> str:
    """The CSV text of `rows` (one per record; keys beyond `columns` are left out): the header
    `columns`, then each row's values in that order, None as an empty cell, lines ending in \\n."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([row[k] for k in columns])  # (csv writes None as an empty cell)
    return buf.getvalue()


def write_csv(path: str | Path, columns: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> Path:
    """Atomically write `csv_text(columns, rows)` to `path`; returns the path."""
    path = Path(path)
    checkpoint.atomic_write_text(path, csv_text(columns, rows))
    return path
