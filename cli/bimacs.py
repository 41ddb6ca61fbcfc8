"""``bimacs``: the dataset pipeline's command line.

Fixed choices are :class:`~enum.StrEnum` options (typer lists and checks them). They repeat the
pipeline's own declarations (the source profiles, ``DuplicatePolicy``, ``SynthConfig.format``,
``GraphConfig.relations``) because importing those at start-up would cost a second on every
command; a test keeps each equal to its declaration.

Errors: the command group (:class:`_Commands`) reports them as
:mod:`bimacs_taskgraph_cli.errors` does for both command lines: what the user caused (a
:class:`BimacsError`: bad input, a refused file, a failed check; a path that cannot be read; a
bad option) as one line ``error: ...`` and exit 2, anything else as one line naming its type
and exit 3; the global ``--debug`` option (``bimacs --debug ingest ...``) lets the traceback
through instead.
"""

from __future__ import annotations

import errno
import os
from enum import StrEnum
from itertools import accumulate
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from bimacs_taskgraph_cli.errors import Commands
from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt


class _Commands(Commands):
    """The command group: every command's errors as :mod:`bimacs_taskgraph_cli.errors`
    reports them (one line, exit code 2 or 3; ``bimacs --debug``: the traceback)."""

    program = "bimacs"


app = typer.Typer(
    cls=_Commands,
    help="KIT Bimanual Actions dataset pipeline.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
console = Console(stderr=True)


@app.callback()
def _options(
    debug: Annotated[
        bool, typer.Option("--debug", help="show the traceback of an error instead of one line")
    ] = False,
) -> None:
    """KIT Bimanual Actions dataset pipeline."""  # --debug: read by _Commands (ctx.params)


Profile = StrEnum("Profile", ["auto", "kit", "zed", "optitrack"])
Duplicates = StrEnum("Duplicates", ["last", "first", "mean"])
#: ingest.take.COMPRESSIONS (not imported here: the CLI starts without pyarrow; a test checks)
Compression = StrEnum("Compression", ["lz4", "zstd", "snappy", "none"])
ReleaseFormat = StrEnum("ReleaseFormat", ["zip", "dir"])
Relations = StrEnum("Relations", ["files", "recompute"])


#: takes a summary table lists by default (a KIT-scale ingest has 360; the manifest has all)
TABLE_ROWS = 20
RowsOpt = Annotated[
    int, typer.Option(help="takes the summary table lists (failed ones always; 0: all)", min=0)
]


def listed(items: list, always: list[bool], limit: int) -> tuple[list, int]:
    """The items a summary table shows, in their order: every ``always`` one (failed takes)
    and the first others up to ``limit`` rows in all (0: every item); and how many are left
    out."""
    if not limit or len(items) <= limit:
        return list(items), 0
    room = max(limit - sum(always), 0)  # rows left for the others
    others = list(accumulate(not a for a in always))  # the others up to and including each
    keep = [a or n <= room for a, n in zip(always, others)]
    return [x for x, k in zip(items, keep) if k], len(items) - sum(keep)


def _print_hidden(hidden: int, index: Path) -> None:
    """The line under a summary table that :func:`listed` shortened (nothing when it did not)."""
    if hidden:
        console.print(f"... and {hidden} more takes (--rows 0 lists all); every take: {index}",
                      soft_wrap=True)  # fmt: skip


@app.command()
def ingest(
    sources: Annotated[list[Path], typer.Argument(help="folders, release zips, .tar.xz archives")],
    out: Annotated[Path, typer.Option("--out", "-o", help="dataset folder to write")],
    source: Annotated[Profile, typer.Option(help="source profile")] = Profile.auto,
    name: Annotated[str | None, typer.Option(help="dataset name (default: the profile)")] = None,
    duplicates: Annotated[Duplicates, typer.Option(help="duplicate entries")] = Duplicates.last,
    strict: Annotated[bool, typer.Option(help="stop at the first bad take")] = False,
    allow_missing_labels: Annotated[
        bool, typer.Option(help="ingest takes without ground truth")
    ] = False,
    jobs: Annotated[
        int, typer.Option("--jobs", "-j", min=0, max=256, help="worker processes (0: all cores)")
    ] = 0,
    compression: Annotated[
        Compression, typer.Option(help="the tables' Parquet codec (a finished take keeps its own)")
    ] = Compression.lz4,
    rows: RowsOpt = TABLE_ROWS,
    quiet: QuietOpt = False,
) -> None:
    """Read recordings into canonical per-take Parquet tables and a manifest."""
    from bimacs_pipeline.ingest.run import ingest as run
    from bimacs_pipeline.ingest.take import TakeOptions

    with CommandProgress(console, quiet) as progress:
        task = progress.add_task("ingest: takes", total=None)

        def on_progress(kind: str, done: int, total: int) -> None:
            progress.update(task, total=total, completed=done)

        result = run(
            sources,
            out,
            source=source.value,
            name=name,
            options=TakeOptions(
                duplicates=duplicates.value,  # type: ignore[arg-type]
                allow_missing_labels=allow_missing_labels,
                compression=compression.value,
            ),
            strict=strict,
            jobs=jobs or None,
            on_progress=on_progress,
        )
    for w in result.warnings:
        console.print(Text("warning: ", style="yellow") + Text(w), soft_wrap=True)
    table = Table(title=f"ingest -> {out}")
    table.add_column("take", no_wrap=True)
    for col in ("status", "frames", "instances", "fps"):
        table.add_column(col, no_wrap=True)
    table.add_column("quirks / error", overflow="fold")
    shown, hidden = listed(result.results, [r.status == "failed" for r in result.results], rows)
    for r in shown:
        style = {"failed": "red", "skipped": "dim"}.get(r.status, "")
        table.add_row(
            r.take_id,
            r.status,
            str(r.n_frames or ""),
            str(r.instances or ""),
            f"{r.fps:g}" if r.fps else "",
            r.error or "; ".join(r.notes),
            style=style,
        )
    Console(width=max(Console().width, 140)).print(table)
    _print_hidden(hidden, out / "manifest.json")
    counts = {
        s: sum(r.status == s for r in result.results) for s in ("ingested", "skipped", "failed")
    }
    console.print(
        ", ".join(f"{v} {k}" for k, v in counts.items()) + f"; manifest: {out / 'manifest.json'}"
    )
    if result.failed:
        raise typer.Exit(1)


@app.command()
def synth(
    out: Annotated[Path, typer.Argument(help="folder to write the release files into")],
    subjects: Annotated[int, typer.Option(min=1, max=100, help="subjects")] = 3,
    takes: Annotated[int, typer.Option(min=1, max=100, help="takes per subject and task")] = 4,
    tasks: Annotated[
        str, typer.Option(help="comma-separated tasks (full or short names)")
    ] = "cooking,clear_up",
    seed: Annotated[int, typer.Option(min=0, max=2**32 - 1, help="random seed")] = 0,
    fmt: Annotated[
        ReleaseFormat, typer.Option("--format", help="zip (the KIT release) or dir")
    ] = ReleaseFormat.zip,
    object_labels: Annotated[
        bool, typer.Option(help="also write object-labelled ground truth")
    ] = True,
    quiet: QuietOpt = False,
) -> None:
    """Generate a synthetic dataset in the KIT release format (the embedded default)."""
    from bimacs_pipeline.synth import SynthConfig, generate
    from bimacs_pipeline.vocab import resolve_task

    try:
        cfg = SynthConfig(
            tasks=tuple(resolve_task(t.strip()) for t in tasks.split(",")),
            subjects=subjects,
            takes=takes,
            seed=seed,
            format=fmt.value,  # type: ignore[arg-type]
            object_labels=object_labels,
        )
        cfg.validate()
    except (KeyError, ValueError) as e:  # an unknown or unscripted task, a count below 1
        raise typer.BadParameter(str(e)) from None
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task("synth: takes", total=None)
        paths = generate(out, cfg, lambda done, total: prog.update(bar, total=total,
                                                                   completed=done))
    for p in paths:
        console.print(str(p))


@app.command("build-graphs")
def build_graphs_cmd(
    dataset: Annotated[Path, typer.Argument(help="an ingested dataset folder")],
    out: Annotated[Path, typer.Option("--out", "-o", help="shard folder to write")],
    config: Annotated[
        Path | None, typer.Option(help="GraphConfig as JSON (partial is fine)")
    ] = None,
    H: Annotated[int | None, typer.Option("--H", help="history frames")] = None,
    S: Annotated[int | None, typer.Option("--S", help="history sample rate")] = None,
    P: Annotated[int | None, typer.Option("--P", help="prediction horizon")] = None,
    n_past: Annotated[int | None, typer.Option(help="history action-object pairs")] = None,
    mirror: Annotated[bool | None, typer.Option(help="add mirrored copies")] = None,
    speeds: Annotated[str | None, typer.Option(help="speed factors, e.g. 0.8,1.25")] = None,
    relations: Annotated[
        Relations | None, typer.Option(help="relations read from the files or recomputed")
    ] = None,
    formats: Annotated[str, typer.Option(help="parquet,hdf5")] = "parquet,hdf5",
    force: Annotated[bool, typer.Option(help="rebuild even when up to date")] = False,
    rows: RowsOpt = TABLE_ROWS,
    quiet: QuietOpt = False,
) -> None:
    """Preprocess, augment and write the per-frame graphs as Parquet and HDF5 shards."""
    import orjson

    from bimacs_pipeline.graphs import GraphConfig, build_graphs

    d = {}  # partial: from_dict keeps the defaults (a window's stride left out follows its S)
    if config is not None:
        try:
            d.update(orjson.loads(config.read_bytes()))
        except (OSError, orjson.JSONDecodeError, TypeError, ValueError) as e:
            raise typer.BadParameter(f"--config {config}: {e}") from None
    for key, val in (("H", H), ("S", S), ("P", P), ("n_past", n_past)):
        if val is not None:
            d["window"] = {**d.get("window", {}), key: val}
    for key, val in (("mirror", mirror), ("relations", relations and relations.value)):
        if val is not None:
            d[key] = val
    if speeds is not None:
        try:
            d["speeds"] = [float(x) for x in speeds.split(",") if x.strip()]
        except ValueError:
            raise typer.BadParameter(f"--speeds {speeds!r}: comma-separated numbers, e.g. "
                                     "0.8,1.25") from None  # fmt: skip
    chosen = tuple(f.strip() for f in formats.split(",") if f.strip())
    if not chosen or not set(chosen) <= {"parquet", "hdf5"}:
        raise typer.BadParameter(f"--formats {formats!r}: parquet, hdf5 or both (comma-separated)")
    try:
        cfg = GraphConfig.from_dict(d)
    except (TypeError, ValueError) as e:
        raise typer.BadParameter(str(e)) from None
    with CommandProgress(console, quiet) as prog:
        task = prog.add_task("build-graphs", total=None)

        def on_progress(done: int, total: int, take_id: str) -> None:
            prog.update(task, total=total, completed=done, description=f"build-graphs {take_id}")

        res = build_graphs(
            dataset,
            out,
            cfg,
            formats=chosen,
            force=force,
            on_progress=on_progress,
        )
    rep = res.meta.report
    for note in res.notes:
        console.print(note, soft_wrap=True)
    if res.skipped:
        console.print(f"up to date: {out} (use --force to rebuild)")
    table = Table(title=f"build-graphs -> {out}")
    for col in ("take", "nodes kept", "frames", "fps", "targets", "dropped / changed"):
        table.add_column(col, overflow="fold")
    shown, hidden = listed(rep["takes"], [False] * len(rep["takes"]), rows)
    for t in shown:
        table.add_row(
            t["take_id"],
            f"{t['nodes_kept']}/{t['nodes_in']}",
            str(t["frames"]),
            f"{t['fps']:g}",
            "inferred" if t["targets_inferred"] else "ground truth",
            "; ".join(t["history"]),
        )
    Console(width=max(Console().width, 140)).print(table)
    _print_hidden(hidden, out / "shards.json")
    sizes = ", ".join(
        f"{k} {v / 1e6:.2f} MB ({rep['bytes_per_sample'][k]:.0f} B/sample)"
        for k, v in rep["bytes"].items()
    )
    console.print(
        f"{rep['take_graphs']} take graphs ({len(rep['takes'])} recordings), "
        f"{rep['frames']} frames, {rep['samples']} samples "
        f"({rep['samples_unaugmented']} unaugmented); {sizes}; "
        f"{rep['seconds']:.1f} s",
        soft_wrap=True,
    )


def _print_rows(title: str, head: list[str], rows: list[list[str]]) -> None:
    table = Table(title=title)
    for col in head:
        table.add_column(col, overflow="fold")
    for r in rows:
        table.add_row(*r)
    Console(width=max(Console().width, 140)).print(table)


@app.command()
def stats(
    folder: Annotated[Path, typer.Argument(help="an ingested dataset or a shard folder")],
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="write stats.md, stats.json, stats.png")
    ] = None,
) -> None:
    """Frames, objects, action segments and durations, quirks, relation frequencies."""
    from bimacs_pipeline.inspect.stats import TABLES, compute_stats
    from bimacs_pipeline.inspect.stats_report import write_stats

    result = compute_stats(folder)
    for title, rows_of in TABLES.items():
        _print_rows(f"{title}: {folder}", *rows_of(result))
    if out is not None:
        for p in write_stats(result, out):
            console.print(str(p))


@app.command()
def validate(
    folder: Annotated[Path, typer.Argument(help="an ingested dataset or a shard folder")],
) -> None:
    """Check schemas, format version, checksums and cross-table consistency (exit 1 if not)."""
    from bimacs_pipeline.inspect.validate import validate as run

    if not folder.is_dir():  # nothing to check: the path is the user's to fix, not a finding
        code = errno.ENOTDIR if folder.exists() else errno.ENOENT
        raise OSError(code, os.strerror(code), str(folder))
    result = run(folder)
    if result.problems:
        _print_rows(
            f"validate: {len(result.problems)} problem(s) in {folder}",
            ["file", "problem"],
            [[p.path, p.problem] for p in result.problems],
        )
    console.print(result.summary(), soft_wrap=True)
    if not result.ok:
        raise typer.Exit(1)


@app.command()
def show(
    folder: Annotated[Path, typer.Argument(help="an ingested dataset or a shard folder")],
    take: Annotated[str, typer.Argument(help="take id, or its unique end (subject/task/take)")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG file to write")],
    frame: Annotated[int | None, typer.Option(help="frame to show (default: the middle)")] = None,
    frames: Annotated[
        str | None, typer.Option(help="frame range A:B (trails over it, scene at B-1)")
    ] = None,
) -> None:
    """Top and side views, the relation graph and both hands' timelines at one frame, as PNG."""
    from bimacs_pipeline.inspect.show import show_take

    path, view, f = show_take(folder, take, out, frame=frame, frames=frames)
    console.print(f"{path}: {view.take_id}, frame {f} of {view.n_frames}")


@app.command("export-lerobot")
def export_lerobot_cmd(
    dataset: Annotated[Path, typer.Argument(help="an ingested dataset folder")],
    out: Annotated[Path, typer.Option("--out", "-o", help="folder to write the export into")],
    fps: Annotated[
        float | None, typer.Option(help="frame rate (takes at other rates are resampled)")
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="replace a previous export in --out (never a "
                           "folder holding anything else)")
    ] = False,
    quiet: QuietOpt = False,
) -> None:
    """Write the dataset in the LeRobot v3.0 layout: one episode per take (into a new or
    empty --out; a previous export there only with --force)."""
    from bimacs_pipeline.export.lerobot import export_lerobot

    with CommandProgress(console, quiet) as prog:
        task = prog.add_task("export-lerobot", total=None)

        def on_progress(done: int, total: int, take_id: str) -> None:
            prog.update(task, total=total, completed=done, description=f"export {take_id}")

        res = export_lerobot(dataset, out, fps=fps, on_progress=on_progress, force=force)
    feats = res.info["features"]
    _print_rows(
        f"export-lerobot -> {out} (LeRobot {res.info['codebase_version']})",
        ["feature", "dtype", "shape"],
        [[k, f["dtype"], str(f["shape"])] for k, f in feats.items()],
    )
    more = f"; resampled to {res.fps:g} fps: {len(res.resampled)} takes" if res.resampled else ""
    console.print(
        f"{res.episodes} episodes, {res.frames} frames at {res.fps:g} fps, "
        f"{res.slots} object slots{more}",
        soft_wrap=True,
    )


@app.command()
def schemas(
    folder: Annotated[Path, typer.Argument(help="folder to write into")] = Path("schemas"),
) -> None:
    """Write the published JSON schemas of the ingest tables and the graph shard tables."""
    from bimacs_pipeline.graphs.format import write_schema_files as write_graph_schemas
    from bimacs_pipeline.schema import write_schema_files as write_ingest_schemas

    for p in [*write_ingest_schemas(folder), *write_graph_schemas(folder)]:
        console.print(str(p))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
