"""``taskgraph reproduce CONFIG``: one reported table regenerated end to end, from the data to
a Markdown table and a figure (registered on the app in :mod:`bimacs_taskgraph_cli.taskgraph`).

A reproduce config (``configs/reproduce/*.toml``, format in ``docs/reproduce.md``; its schema,
loader and plan in :mod:`bimacs_taskgraph_cli.reproduce_config`) lists the
toolkit's command lines (``bimacs ...``, ``taskgraph ...``, ``python benchmarks/X.py ...``) as
``[[step]]`` tables, each run as a subprocess of this interpreter in the repository root, its
output in ``OUT/logs/``; and a ``[publish]`` table naming the Markdown table and the figure the
steps produce. Every command of the toolkit skips finished work or resumes, so a rerun after an
interruption continues where the last one stopped. At the end the table is written with a
provenance block (date, machine, commit, the command, wall times) into ``OUT/published/`` and,
for a full run, into ``docs/results/``. ``--smoke`` runs each step's small form into its own
folder and never publishes: it checks that the pipeline runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import shutil
import subprocess
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, BinaryIO

import typer

from bimacs_pipeline.errors import BimacsError
from bimacs_pipeline.io import atomic_write_bytes
from bimacs_taskgraph_cli.errors import console, fail
from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt
from bimacs_taskgraph_cli.reproduce_config import (
    MARKER,
    PUBLISH_ROOT,
    REPO,
    Command,
    ReproduceConfig,
    fill,
    load_config,
    placeholder_values,
    plan,
    shell_line,
    shown_path,
)


def prepare_out(out: Path, config: Path, smoke: bool) -> bool:
    """Make ``out`` ready: a --smoke run starts from an empty folder (a previous smoke folder
    of the same config is cleared; any other non-empty folder is refused); a full run keeps
    what it finds (its commands skip finished work) unless a smoke run or another config
    wrote it. Returns whether the run continues one that this config began there."""
    marker = out / MARKER
    mine = {"config": str(config.resolve()), "smoke": smoke}
    if out.exists() and any(out.iterdir()):
        try:
            found = json.loads(marker.read_text())
        except (OSError, ValueError):
            found = None
        if found is None:
            if smoke:
                raise BimacsError(
                    f"{out}: not empty and not a work folder of taskgraph "
                    "reproduce; give --out a new or empty folder"
                )
        elif found.get("smoke") and not smoke:
            raise BimacsError(f"{out}: holds a --smoke run; give --out another folder")
        elif found.get("config") != mine["config"]:
            raise BimacsError(
                f"{out}: holds the run of {found.get('config')}; give --out another folder"
            )
        elif smoke:
            shutil.rmtree(out)
        else:
            out.mkdir(parents=True, exist_ok=True)
            marker.write_text(json.dumps(mine) + "\n")
            return True
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(mine) + "\n")
    return False


# --- running ---------------------------------------------------------------------------------


def _clock(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()[:60]


def _stdout(c: Command, log: BinaryIO) -> contextlib.AbstractContextManager[BinaryIO]:
    """Where a step's standard output goes: its ``stdout`` file, else its log."""
    if c.stdout is None:
        return contextlib.nullcontext(log)
    c.stdout.parent.mkdir(parents=True, exist_ok=True)
    return open(c.stdout, "wb")


def step_env(smoke: bool) -> dict[str, str]:
    """The steps' environment: this one's; a --smoke run's steps compute on one thread each
    (``OMP_NUM_THREADS=1`` unless set), since tiny batches on a shared machine run several
    times slower on two threads than on one."""
    env = dict(os.environ)
    if smoke:
        env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_steps(commands: list[Command], out: Path, quiet: bool, smoke: bool = False) -> list[float]:
    """Run the commands one after the other in the repository root, each one's output in
    ``out/logs/NN-name.log``; their wall times. The first that fails ends the run (exit 1, one
    line naming it, its exit code and its log)."""
    env = step_env(smoke)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    times: list[float] = []
    n = len(commands)
    with CommandProgress(console, quiet) as prog:
        for i, c in enumerate(commands, 1):
            bar = prog.add_task(f"[{i}/{n}] {c.name}", total=1)
            log = logs / f"{i:02d}-{_slug(c.name)}.log"
            t0 = time.perf_counter()
            with open(log, "wb") as err, _stdout(c, err) as stdout:
                err.write(f"$ {shell_line(c.argv)}\n".encode())
                err.flush()
                rc = subprocess.run(
                    c.executable(),
                    cwd=REPO,
                    stdin=subprocess.DEVNULL,
                    env=env,
                    stdout=stdout,
                    stderr=err,
                    check=False,
                ).returncode
            times.append(time.perf_counter() - t0)
            if rc != 0:
                prog.update(bar, description=f"[{i}/{n}] {c.name}: failed")
                fail(
                    f"step {i}/{n} {c.name!r} ({shell_line(c.argv)}) exited with code {rc}; "
                    f"its output: {log}",
                    1,
                )
            prog.update(bar, completed=1)  # the live bar and the plain line show the wall time
    return times


# --- publishing ------------------------------------------------------------------------------


def machine() -> str:
    """The platform, the CPU count, torch's version and the GPU (or "no GPU")."""
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
        version = f"torch {torch.__version__}"
    except ImportError:
        gpu, version = "no GPU", "no torch"
    return f"{platform.platform()}; {os.cpu_count()} CPUs; {version}; {gpu}"


def commit() -> str | None:
    """The checked-out commit, marked where the tree has uncommitted changes; None without git."""

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, check=True, capture_output=True,
                              text=True).stdout  # fmt: skip

    try:
        head = git("rev-parse", "--short", "HEAD").strip()
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{head}{' (with uncommitted changes)' if dirty.strip() else ''}"


def _demoted(markdown: str) -> str:
    """The table's own headings one level down (the page has one title), code left alone."""
    lines, fenced = [], False
    for line in markdown.splitlines():
        fenced ^= line.startswith("```")
        lines.append(f"#{line}" if not fenced and re.match(r"#{1,5} ", line) else line)
    return "\n".join(lines).strip() + "\n"


def _steps(n: int) -> str:
    return f"{n} step{'s' if n != 1 else ''}"


def render(
    cfg: ReproduceConfig,
    command: str,
    commands: list[Command],
    times: list[float],
    total: float,
    table: str,
    figure: str | None,
    smoke: bool,
    code: str | None = None,
    continued: bool = False,
) -> str:
    """The published page: the title, the provenance block, the figure, the table. ``code``:
    the commit the steps ran (:func:`commit` when the run began; default: now)."""
    rows = [
        ("date", datetime.now(UTC).strftime("%Y-%m-%d")),
        ("machine", machine()),
        ("commit", code if code is not None else commit()),
        ("command", f"`{command}`"),
        ("wall time", f"{_clock(total)} " + (
            f"(this invocation, {_steps(len(commands))}; it continued an earlier run in the same "
            "folder, whose finished work it skipped)" if continued
            else f"(the whole run, {_steps(len(commands))})")),
    ]
    head = [f"# {cfg.title}", ""]
    if smoke:
        head += [
            "**A --smoke run** (tiny data and budgets): it checks that the pipeline runs; "
            "its numbers mean nothing.",
            "",
        ]
    head += [
        f"Regenerated by `{command}` (`docs/reproduce.md`); do not edit by hand.",
        "",
        "| | |",
        "|---|---|",
        *(f"| {k} | {v} |" for k, v in rows if v is not None),
        "",
        f"<details><summary>wall time per step ({_steps(len(commands))})</summary>",
        "",
        "| step | command | wall time |",
        "|---|---|---:|",
        *(
            f"| {c.name} | `{shell_line(c.argv)}` | {_clock(t)} |"
            for c, t in zip(commands, times, strict=True)
        ),
        "",
        "</details>",
        "",
    ]
    if cfg.about:
        head += [" ".join(cfg.about.split()), ""]
    if figure:
        head += [f"![{cfg.publish.name}]({figure})", ""]
    return "\n".join(head) + "\n" + _demoted(table)


def first_table(markdown: str) -> str:
    """The first Markdown table of ``markdown`` and the note line right after it, if any."""
    lines = markdown.splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("|")), None)
    if start is None:
        return ""
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    rest = [lines[end + 1]] if end + 1 < len(lines) and not lines[end] and lines[end + 1
            ].startswith("(") else []  # fmt: skip
    return "\n".join(lines[start:end] + (["", *rest] if rest else []))


def readme_block(cfg: ReproduceConfig, command: str, page: Path, figure: Path | None,
                 readme: Path, code: str | None, table: str) -> str:  # fmt: skip
    """What a full run writes into the README between its markers: the title with its date,
    machine and commit, the table's first table, the figure, a link to the full page."""
    def rel(p: Path) -> str:
        return Path(os.path.relpath(p, readme.parent)).as_posix()

    name = cfg.publish.name
    day = datetime.now(UTC).strftime("%Y-%m-%d")
    lines = [f"<!-- reproduce:{name} (written by `{command}`; do not edit by hand) -->",
             f"**{cfg.title}** ({day}; {machine()}; commit {code or 'unknown'}; "
             f"the full page: [{rel(page)}]({rel(page)}))", "", first_table(table)]  # fmt: skip
    if figure is not None:
        lines += ["", f"![{name}]({rel(figure)})"]
    return "\n".join([*lines, f"<!-- /reproduce:{name} -->"])


def update_readme(readme: Path, name: str, block: str) -> None:
    """Replace the README's block between ``<!-- reproduce:NAME`` and ``<!-- /reproduce:NAME -->``
    with ``block``, atomically; a README without both markers is an error naming them."""
    text = readme.read_text(encoding="utf-8") if readme.is_file() else ""
    found = re.search(rf"<!-- reproduce:{re.escape(name)}\b.*?<!-- /reproduce:{re.escape(name)}"
                      r" -->", text, flags=re.S)  # fmt: skip
    if found is None:
        fail(f"{readme}: no <!-- reproduce:{name} --> ... <!-- /reproduce:{name} --> block to "
             "write the table into; add both markers where it belongs", 1)  # fmt: skip
    atomic_write_bytes(readme, (text[:found.start()] + block + text[found.end():]).encode())


def command_line(config: Path, smoke: bool = False) -> str:
    """``taskgraph reproduce CONFIG``, the config relative to the repository where it is in it."""
    path = config.resolve()
    shown = path.relative_to(REPO) if path.is_relative_to(REPO) else path
    return f"taskgraph reproduce {shown}{' --smoke' if smoke else ''}"


# --- the command -----------------------------------------------------------------------------


def reproduce(
    config: Annotated[Path, typer.Argument(help="reproduce config (configs/reproduce/*.toml)")],
    smoke: Annotated[
        bool,
        typer.Option(
            "--smoke",
            help="run the small form (tiny data and budgets) to check "
            "that the pipeline runs; never publishes",
        ),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="work folder (default: runs/reproduce/NAME; with --smoke, NAME-smoke)",
        ),
    ] = None,
    publish: Annotated[
        bool, typer.Option(help="copy the table and figure of a full run into --publish-to")
    ] = True,
    publish_to: Annotated[
        Path | None, typer.Option(help="folder a full run publishes into (default: docs/results)")
    ] = None,
    readme: Annotated[
        Path | None, typer.Option(help="README a full run of a config with publish.readme "
                                       "writes its table into (default: the repository's)")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="print the commands and run nothing")
    ] = False,
    quiet: QuietOpt = False,
) -> None:
    """Regenerate one reported table end to end, from the data to a Markdown table and a
    figure: the config's steps (the toolkit's own commands, which skip finished work, so a
    rerun resumes) into the work folder, then the table with its provenance (date, machine,
    commit, this command, wall times) into docs/results/. Exit code 1 when a step fails."""
    cfg = load_config(config)
    stem = config.stem + ("-smoke" if smoke else "")
    out = (out or REPO / "runs" / "reproduce" / stem).absolute()
    commands = plan(cfg, out, smoke)
    if dry_run:
        for c in commands:
            typer.echo(shell_line(c.argv) + (f" > {shown_path(str(c.stdout))}" if c.stdout else ""))
        return
    continued = prepare_out(out, config, smoke)
    t0, code = time.perf_counter(), commit()  # the code the steps run, not what is there later
    times = run_steps(commands, out, quiet, smoke)
    values = placeholder_values(cfg, out, smoke)[0]
    produced = [Path(fill(p, values)) for p in (cfg.publish.table, cfg.publish.figure) if p]
    for p in produced:
        if not p.is_file():
            fail(f"{config}: publish: the steps did not produce {p}", 1)
    name = cfg.publish.name
    figure = f"{name}.png" if cfg.publish.figure else None
    page = render(
        cfg,
        command_line(config, smoke),
        commands,
        times,
        time.perf_counter() - t0,
        produced[0].read_text(encoding="utf-8"),
        figure,
        smoke,
        code,
        continued,
    )
    targets = [out / "published"]
    if publish and not smoke:
        targets.append((publish_to or PUBLISH_ROOT).absolute())
    for folder in targets:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / f"{name}.md").write_text(page, encoding="utf-8")
        if figure:
            shutil.copyfile(produced[1], folder / figure)
    where = targets[-1] / f"{name}.md"
    if cfg.publish.readme and len(targets) > 1:
        readme = (readme or REPO / "README.md").absolute()
        shown_fig = targets[-1] / figure if figure else None
        update_readme(readme, name, readme_block(cfg, command_line(config, smoke), where,
                                                 shown_fig, readme, code,
                                                 produced[0].read_text(encoding="utf-8")))
    what = "smoke run" if smoke else "run"
    note = "" if len(targets) > 1 else " (not published)"
    console.print(
        f"{what} done in {_clock(time.perf_counter() - t0)}: {where}{note}",
        soft_wrap=True,
        markup=False,
        highlight=False,
    )
