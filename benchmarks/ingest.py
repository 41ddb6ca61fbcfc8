"""Ingest throughput next to the raw rate of merely reading and decoding the same files.

    python benchmarks/ingest.py [--repeat 3] [--kit DIR] [--only zed-folder,kit-zips,...]
                                [--baseline OTHER_CHECKOUT/.venv/bin] [--markdown FILE]

Inputs (each one row group of the table):

* ``kit-zips``: a KIT-scale synthetic release (``bimacs synth DIR --subjects 6 --takes 30``:
  360 takes, about 195,000 frames, the three KIT zips); written once into ``--kit`` (default
  ``$TMPDIR/bimacs-bench-kit``) and reused;
* ``zed-tar``, ``optitrack-tar``: the real recordings as shipped (``../shared/data/real``);
* ``zed-folder``, ``optitrack-folder``: the same unpacked into a temporary folder.

For each input, in the same run and interleaved (repeat r runs every variant once before
repeat r + 1), best of ``--repeat``:

* ``raw``: one core reads every JSON member and decodes it with orjson (the standard library
  decoder where orjson refuses a member: those holding NaN), nothing else. Zips are read with
  :mod:`zipfile`, tar archives with :mod:`tarfile` (including the xz decompression, which
  ingest pays too), folders with ``open().read()``;
* ``raw, ingest's zip reader`` (zips only): the same with the reader ingest uses (one
  central-directory pass, members inflated from a mapping by libdeflate where the optional
  ``deflate`` package is installed, else zlib, CRC-32 checked), to show what the reader gains;
* ``bimacs ingest -j 1`` and ``-j 2``: the whole command as a fresh process (interpreter start,
  imports, listing, parsing, writing, manifest) into a fresh folder.

  The project's own modules are byte-compiled first (:mod:`compileall`, into their
  ``__pycache__``), as any second run of an installed command finds them: an editable install
  under ``PYTHONDONTWRITEBYTECODE`` would otherwise recompile them at every start, about 80 ms
  of each command;
* with ``--baseline BIN``: the same two commands with the ``bimacs`` of another checkout's
  environment (``BIN/bimacs``, e.g. the code before a change), in the same interleaved
  loop, so that before and after see the same load.

The ratio is raw seconds / ingest seconds (higher is faster; 1.0 = ingest takes as long as
merely reading and decoding). The targets: KIT zips >= 1.6 with 2 cores and >= 0.7 with
one; the unpacked ZED folder's whole process within 2x of its raw time (ratio >= 0.5).

``raw`` runs on one core and ``-j 2`` on two, so a ``-j 2`` ratio also measures how much of a
second core the host gives. Before each repeat of each input the script times one CPU-bound
loop alone and two at once in two processes, and prints the range of ``2 x alone / together``
(2.00: two free cores; on a shared virtual machine it was seen anywhere from 1.1 to 2.0), so that
a ``-j 2`` figure can be read against the cores the run had.
"""

from __future__ import annotations

import argparse
import compileall
import json
import multiprocessing as mp
import multiprocessing.pool
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import orjson
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
REAL = REPO.parent / "shared" / "data" / "real"
TARS = {"zed": REAL / "ours_zed_cooking.tar.xz", "optitrack": REAL / "optitrack_cooking.tar.xz"}
BIMACS = Path(sys.executable).with_name("bimacs")


def _decode(data: bytes) -> object:
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)  # NaN / Infinity literals


def raw_zips(paths: list[Path]) -> int:
    frames = 0
    for p in paths:
        with zipfile.ZipFile(p) as z:
            for name in z.namelist():
                if name.endswith(".json"):
                    _decode(z.read(name))
                    frames += "/3d_objects/" in name
    return frames


def raw_zips_mmap(paths: list[Path]) -> int:
    from bimacs_pipeline.ingest.sources import ZipSource

    frames = 0
    for p in paths:
        src = ZipSource(p)
        for name in src.names():
            if name.endswith(".json"):
                _decode(src.read(name))
                frames += "/3d_objects/" in name
    return frames


def raw_tar(path: Path) -> int:
    frames = 0
    with tarfile.open(path, "r:*") as tar:
        for m in tar:
            if m.isfile() and m.name.endswith(".json"):
                _decode(tar.extractfile(m).read())  # type: ignore[union-attr]
                frames += "/3d_objects/" in m.name
    return frames


def raw_dir(root: Path) -> int:
    frames = 0
    for dirpath, _, files in os.walk(root):
        for f in files:
            if f.endswith(".json"):
                with open(os.path.join(dirpath, f), "rb") as fh:
                    _decode(fh.read())
                frames += dirpath.endswith("3d_objects")
    return frames


def ingest_process(paths: list[Path], jobs: int, bimacs: Path = BIMACS) -> int:
    """``bimacs ingest`` as its own process into a fresh folder; the frames it ingested."""
    out = Path(tempfile.mkdtemp(prefix="bench_ingest_"))
    try:
        cmd = [str(bimacs), "ingest", *map(str, paths), "--out", str(out / "d"), "-j", str(jobs)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        manifest = orjson.loads((out / "d" / "manifest.json").read_bytes())
        assert not manifest["failed"], manifest["failed"]
        return manifest["n_frames"]
    finally:
        shutil.rmtree(out)


def _spin(n: int = 4_000_000) -> float:
    t0 = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    return time.perf_counter() - t0


def two_core_scaling(pool: mp.pool.Pool) -> float:
    """2 x (one CPU-bound loop alone) / (two at once, one per process): 2.0 on two free cores."""
    alone = min(pool.apply(_spin) for _ in range(2))
    t0 = time.perf_counter()
    pool.map(_spin, [4_000_000] * 2, chunksize=1)
    return 2 * alone / (time.perf_counter() - t0)


def kit_release(folder: Path) -> list[Path]:
    if not (folder / "bimacs_derived_data_3d_objects.zip").exists():
        print(f"writing the KIT-scale synthetic release into {folder} (once, about a minute)")
        subprocess.run(
            [str(BIMACS), "synth", str(folder), "--subjects", "6", "--takes", "30"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    return sorted(folder.glob("*.zip"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--kit", type=Path, default=Path(tempfile.gettempdir()) / "bimacs-bench-kit")
    ap.add_argument("--only", default="", help="comma-separated inputs (default: all)")
    ap.add_argument("--baseline", type=Path, help="bin folder of another checkout's venv")
    ap.add_argument("--markdown", type=Path, help="also write the table(s) as Markdown")
    args = ap.parse_args()
    if not all(p.exists() for p in TARS.values()):
        sys.exit(f"real recordings not found in {REAL}")
    for package in ("bimacs_pipeline", "cli", "taskgraph_models"):
        compileall.compile_dir(REPO / package, quiet=1)
    unpacked = Path(tempfile.mkdtemp(prefix="bench_unpacked_"))
    inputs: dict[str, tuple[list[Path], dict[str, Callable[[], int]]]] = {}
    for name, tar in TARS.items():
        inputs[f"{name}-tar"] = ([tar], {"raw": lambda t=tar: raw_tar(t)})
        folder = unpacked / name
        inputs[f"{name}-folder"] = ([folder], {"raw": lambda f=folder: raw_dir(f)})
    only = [s for s in args.only.split(",") if s]
    wanted = [k for k in ["kit-zips", *inputs] if not only or k in only]
    if "kit-zips" in wanted:
        zips = kit_release(args.kit)
        inputs["kit-zips"] = (
            zips,
            {
                "raw": lambda: raw_zips(zips),
                "raw, ingest's zip reader": lambda: raw_zips_mmap(zips),
            },
        )
    for name, tar in TARS.items():
        if f"{name}-folder" in wanted:
            with tarfile.open(tar) as t:
                t.extractall(unpacked / name, filter="data")
    scaling: list[float] = []
    pool = mp.get_context("fork").Pool(2)
    table = Table(title=f"ingest vs raw read + decode ({os.cpu_count()} cores)")
    for col in ("input", "what", "seconds", "frames/s", "ratio to raw"):
        table.add_column(col, justify="left" if col in ("input", "what") else "right")
    try:
        for key in wanted:
            paths, raws = inputs[key]
            variants: dict[str, Callable[[], int]] = dict(raws)
            for jobs in (1, 2):
                variants[f"bimacs ingest -j {jobs} (whole process)"] = (
                    lambda j=jobs, p=paths: ingest_process(p, j)
                )
                if args.baseline is not None:
                    variants[f"baseline: bimacs ingest -j {jobs}"] = (
                        lambda j=jobs, p=paths: ingest_process(p, j, args.baseline / "bimacs")
                    )
            best = dict.fromkeys(variants, float("inf"))
            frames: dict[str, int] = {}
            for _ in range(args.repeat):
                scaling.append(two_core_scaling(pool))
                for what, fn in variants.items():
                    t0 = time.perf_counter()
                    frames[what] = fn()
                    best[what] = min(best[what], time.perf_counter() - t0)
            n = frames["raw"]
            assert all(v == n for v in frames.values()), frames
            for what, t in best.items():
                table.add_row(key, what, f"{t:.2f}", f"{n / t:,.0f}", f"{best['raw'] / t:.2f}")
            table.add_section()
    finally:
        pool.terminate()
        shutil.rmtree(unpacked)
    Console().print(table)
    from bimacs_pipeline.ingest import zipformat

    inflater = "libdeflate" if zipformat._libdeflate is not None else "zlib"
    notes = [
        f"ingest's zip reader inflates with {inflater}",
        f"two CPU-bound processes ran at {min(scaling):.2f}-{max(scaling):.2f}x one "
        f"({len(scaling)} checks, one before each repeat of each input; 2.00 = two free cores)",
    ]
    for line in notes:
        print(line)
    if args.markdown is not None:
        from _markdown import write_markdown

        write_markdown(args.markdown, [table, *notes])


if __name__ == "__main__":
    main()
