"""``taskgraph``'s deployment commands: the ProMP library, robot demonstrations, the planner's
evaluation in the simulated tabletop and its Table II (registered on the app in
:mod:`bimacs_taskgraph_cli.taskgraph`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.text import Text

from bimacs_taskgraph_cli.progress import CommandProgress, QuietOpt
from bimacs_taskgraph_cli.settings_options import settings_options
from bimacs_taskgraph_cli.taskgraph_options import (
    OutOpt,
    Policy,
    console,
    error_line,
    fail,
    print_summary,
)
from taskgraph_models.recipes import Settings


def promps(
    out: OutOpt,
    task: Annotated[
        str, typer.Option(help="tasks whose robot demos to learn from")
    ] = "cooking,clear_up",
    demos: Annotated[int, typer.Option(min=1, max=1000, help="robot demonstrations per task")] = 15,
    seed: Annotated[int, typer.Option(min=0, max=2**32 - 1, help="seed")] = 0,
    quiet: QuietOpt = False,
) -> None:
    """Learn the ProMP library (one per action) from scripted robot demos in the simulation."""
    from taskgraph_models.planning.evaluate import build_library

    tasks = [t.strip() for t in task.split(",")]
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task("promps: robot demonstrations", total=len(tasks) * demos)
        lib = build_library(tasks, demos, seed, on_demo=lambda t: prog.update(
            bar, advance=1, description=f"promps: {t} demonstrations"))  # fmt: skip
    path = lib.save(out if out.suffix == ".json" else out / "promps.json")
    console.print(f"{len(lib)} ProMPs ({', '.join(lib.actions())}) -> {path}")


def robot_demos(
    out: OutOpt,
    task: Annotated[str, typer.Option(help="tasks")] = "cooking,clear_up",
    n: Annotated[int, typer.Option(min=1, max=1000, help="demonstrations per task")] = 15,
    seed: Annotated[int, typer.Option(min=0, max=2**32 - 1, help="seed")] = 0,
) -> None:
    """Scripted robot demonstrations in the simulation, written in the KIT release format
    (ingest them with `bimacs ingest OUT --out DATASET --name robot` for finetuning)."""
    import numpy as np

    from tabletop_sim import robot_demonstrations, write_release

    rng = np.random.default_rng(seed)
    recs = [r for t in task.split(",") for r in robot_demonstrations(t.strip(), n, rng)]
    for p in write_release(recs, out):
        console.print(str(p))


def collect_eval(
    root: Annotated[Path, typer.Argument(help="folder holding plan-eval outputs (trials.csv)")],
) -> None:
    """Gather every trials.csv below ROOT into ROOT/table2.md and ROOT/table2.csv."""
    import pandas as pd

    from bimacs_pipeline.io import atomic_write_bytes
    from taskgraph_models.planning.evaluate import table_two

    files = sorted(root.rglob("trials.csv"))
    if not files:
        fail(f"no trials.csv below {root}")
    tables = []
    for f in files:
        try:
            tables.append(pd.read_csv(f))
        except (ValueError, pd.errors.ParserError) as e:  # also empty or not UTF-8
            fail(f"{f}: not a readable trials table: {error_line(e)}")
    df = pd.concat(tables, ignore_index=True)
    try:
        md = table_two(df)
    except KeyError as e:
        fail(f"{root}: a trials.csv below lacks the column {e}; rerun plan-eval")
    atomic_write_bytes(root / "table2.csv", df.to_csv(index=False).encode())
    atomic_write_bytes(root / "table2.md", md.encode())
    print_summary(root / "table2.md")


@settings_options(sections=("planner",))
def plan_eval_cmd(
    out: OutOpt,
    settings: Settings,
    checkpoint: Annotated[Path | None, typer.Option(help="bundle from `taskgraph export`")] = None,
    task: Annotated[str, typer.Option(help="cooking or clear_up")] = "clear_up",
    trials: Annotated[int, typer.Option(min=1, max=10000, help="trials")] = 10,
    library: Annotated[Path | None, typer.Option(help="ProMP library (default: learn one)")] = None,
    policy: Annotated[
        Policy, typer.Option(help="model (the planner) or an expert reference")
    ] = Policy.model,
    seed: Annotated[int, typer.Option(min=0, max=2**32 - 1, help="seed of the scenes")] = 0,
    max_seconds: Annotated[
        float, typer.Option(min=0.1, max=3600.0, help="trial time limit (simulated s)")
    ] = 60.0,
    quiet: QuietOpt = False,
) -> None:
    """Planner trials in the simulated tabletop: Table II (success, infeasibility, RMSE), with
    the recipe's planner settings (every PlannerConfig field is an option)."""
    from bimacs_pipeline.vocab import DEFAULT_VOCABULARY
    from tabletop_sim import get_task
    from taskgraph_models.bundle import Bundle
    from taskgraph_models.planning.evaluate import build_library, plan_eval
    from taskgraph_models.planning.library import ProMPLibrary

    policy = policy.value
    lib = ProMPLibrary.load(library) if library else build_library(["cooking", "clear_up"], 15)
    if policy != "expert" and (missing := [a for a in get_task(task).primitives if a not in lib]):
        console.print(Text("warning: ", style="yellow") + Text(
            f"{library or 'the learnt library'}: no primitive for {', '.join(missing)}, which "
            f"the robot executes in {task}; the planner gives such candidates no motion score "
            "and cannot execute them, so the trials measure the library's gaps"),
            soft_wrap=True)  # fmt: skip
    bundle = None
    if policy == "model":
        if checkpoint is None:
            raise typer.BadParameter("--checkpoint is required with --policy model")
        # the simulator speaks the toolkit's vocabulary: a bundle recording another order of
        # the same names would read every action and object id as another one
        bundle = Bundle.from_pretrained(checkpoint, expect_vocabulary=DEFAULT_VOCABULARY)
    with CommandProgress(console, quiet) as prog:
        bar = prog.add_task(f"plan-eval {task}: trials", total=trials)
        plan_eval(task, trials, lib, out, bundle, cfg=settings.planner, seed=seed,
                  policy=policy, max_seconds=max_seconds,
                  on_trial=lambda i, r: prog.advance(bar))  # fmt: skip
    print_summary(out / "summary.md")
    console.print(f"trials: {out}/trials.csv; one trial: {out}/trial0.png")
