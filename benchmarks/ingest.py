"""Ingest throughput on the real recordings, next to the raw read-and-parse rate.

    python benchmarks/ingest.py [--repeat 3]

For each form of the input (the .tar.xz archives as shipped, and the same files unpacked into a
folder) it measures, in the same run:

* reference: read every JSON member and decode it with the parser ingest uses (orjson), nothing
  else (for the archives this includes the xz decompression, which ingest pays too);
* ``bimacs ingest`` on one core (``jobs=1``) and on all cores, into a fresh folder each time.

It prints frames/s and the ratio to the reference (target: >= 0.70 on one core, faster with two).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import orjson
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL = REPO.parent / "shared" / "data" / "real"
TARS = [REAL / "ours_zed_cooking.tar.xz", REAL / "optitrack_cooking.tar.xz"]


def raw_tar() -> int:
    frames = 0
    for p in TARS:
        with tarfile.open(p, "r:*") as tar:
            for m in tar:
                if m.isfile() and m.name.endswith(".json"):
                    orjson.loads(tar.extractfile(m).read())  # type: ignore[union-attr]
                    frames += "/3d_objects/" in m.name
    return frames


def raw_dir(root: Path) -> int:
    frames = 0
    for dirpath, _, files in os.walk(root):
        for f in files:
            if f.endswith(".json"):
                with open(os.path.join(dirpath, f), "rb") as fh:
                    orjson.loads(fh.read())
                frames += dirpath.endswith("3d_objects")
    return frames


def run_ingest(paths: list[Path], jobs: int) -> int:
    from bimacs_pipeline.ingest.run import ingest

    out = Path(tempfile.mkdtemp(prefix="bench_ingest_"))
    try:
        res = ingest(paths, out, jobs=jobs)
        assert not res.failed, [r.error for r in res.failed]
        return sum(r.n_frames for r in res.results)
    finally:
        shutil.rmtree(out)


def best(fn, repeat: int) -> tuple[float, int]:
    times, n = [], 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = fn()
        times.append(time.perf_counter() - t0)
    return min(times), n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if not all(p.exists() for p in TARS):
        sys.exit(f"real recordings not found in {REAL}")
    unpacked = Path(tempfile.mkdtemp(prefix="bench_unpacked_"))
    for p in TARS:
        with tarfile.open(p) as tar:
            tar.extractall(unpacked / p.name.split(".")[0], filter="data")
    dirs = sorted(unpacked.iterdir())
    cores = os.cpu_count() or 1
    table = Table(title=f"ingest throughput, real recordings ({cores} cores)")
    for col in ("input", "what", "seconds", "frames/s", "ratio to raw"):
        table.add_column(col, justify="right" if col != "what" else "left")
    try:
        for label, raw_fn, paths in (
            ("tar.xz", raw_tar, TARS),
            ("folder", lambda: sum(raw_dir(d) for d in dirs), dirs),
        ):
            t_raw, n = best(raw_fn, args.repeat)
            table.add_row(
                label, "raw read + orjson decode", f"{t_raw:.2f}", f"{n / t_raw:,.0f}", "1.00"
            )
            for jobs in sorted({1, cores}):
                t, n2 = best(lambda j=jobs, p=paths: run_ingest(p, j), args.repeat)
                assert n2 == n, (n2, n)
                table.add_row(
                    label,
                    f"bimacs ingest, {jobs} core(s)",
                    f"{t:.2f}",
                    f"{n / t:,.0f}",
                    f"{t_raw / t:.2f}",
                )
    finally:
        shutil.rmtree(unpacked)
    Console().print(table)


if __name__ == "__main__":
    main()
