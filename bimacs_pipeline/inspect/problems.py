"""What ``bimacs validate`` finds: problems named by file, and the checks every table shares.

A check never stops at the first problem: each returns the problems it found, and the
validation goes on with whatever is still readable, so one run lists everything wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bimacs_pipeline.io import sha256_file


@dataclass(frozen=True)
class Problem:
    """One problem: ``path`` relative to the validated folder, ``problem`` in words."""

    path: str
    problem: str

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


@dataclass
class Validation:
    """The outcome of validating one folder."""

    root: Path
    kind: str  # "dataset", "shards" or "unknown"
    problems: list[Problem] = field(default_factory=list)
    #: what was checked, for the summary: takes, tables, rows, checksums
    checked: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, path: str | Path, problem: str) -> None:
        self.problems.append(Problem(str(path), problem))

    def count(self, key: str, n: int = 1) -> None:
        self.checked[key] = self.checked.get(key, 0) + n

    def summary(self) -> str:
        what = ", ".join(f"{v} {k}" for k, v in self.checked.items())
        state = "valid" if self.ok else f"{len(self.problems)} problem(s)"
        return f"{self.root} ({self.kind}): {state}; checked {what or 'nothing'}"


def schema_problems(got: pa.Schema, want: pa.Schema) -> list[str]:
    """Differences of column names, order, types and nullability (metadata is ignored)."""
    out = []
    names, want_names = got.names, want.names
    missing = [n for n in want_names if n not in names]
    extra = [n for n in names if n not in want_names]
    if missing:
        out.append(f"missing column(s) {', '.join(missing)}")
    if extra:
        out.append(f"unexpected column(s) {', '.join(extra)}")
    if not missing and not extra and names != want_names:
        out.append(f"columns in another order: {', '.join(names)}")
    for f in want:
        if f.name not in names:
            continue
        g = got.field(f.name)
        if g.type != f.type:
            out.append(f"column {f.name}: type {g.type}, the schema says {f.type}")
        elif g.nullable != f.nullable:
            out.append(f"column {f.name}: nullable={g.nullable}, the schema says {f.nullable}")
    return out


def read_table(v: Validation, root: Path, rel: str, schema: pa.Schema) -> pa.Table | None:
    """Read ``root/rel`` as Parquet and check its schema; ``None`` when missing, unreadable or
    of another schema (so that the cross-table checks only see tables they can read)."""
    path = root / rel
    if not path.exists():
        v.add(rel, "table missing")
        return None
    try:
        table = pq.read_table(path)
    except Exception as e:  # any reader error is a finding, not a crash
        v.add(rel, f"unreadable Parquet ({type(e).__name__}: {e})")
        return None
    v.count("tables")
    v.count("rows", table.num_rows)
    problems = schema_problems(table.schema, schema)
    for p in problems:
        v.add(rel, p)
    return None if problems else table


def check_sha256(v: Validation, root: Path, rel: str, want: str, where: str) -> None:
    """Compare the file's sha256 with the one recorded in ``where``."""
    path = root / rel
    if not path.exists():
        return  # reported by the reader
    got = sha256_file(path)
    v.count("checksums")
    if got != want:
        v.add(rel, f"sha256 {got[:12]}... does not match {where} ({want[:12]}...)")


def column(table: pa.Table, name: str) -> np.ndarray | None:
    """A column as numpy (dictionary columns as their strings), None when absent."""
    if name not in table.column_names:
        return None
    col = table.column(name).combine_chunks()
    if pa.types.is_dictionary(col.type):
        col = col.cast(col.type.value_type)
    return col.to_numpy(zero_copy_only=False)


def out_of_range(values: np.ndarray | None, lo: int, hi: int) -> str | None:
    """``None`` when every value is in ``[lo, hi)``, else a sentence naming the offenders."""
    if values is None or not len(values):
        return None
    bad = (values < lo) | (values >= hi)
    if not bad.any():
        return None
    first = np.flatnonzero(bad)[0]
    return f"{int(bad.sum())} value(s) outside [{lo}, {hi}) (first: {values[first]} in row {first})"
