"""Progress of the long commands (cli/progress.py): plain lines with counts when stderr is not a
terminal, a live bar when it is, nothing with --quiet; every long command of both CLIs."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console
from typer.testing import CliRunner

from bimacs_taskgraph_cli.bimacs import app as bimacs_app
from bimacs_taskgraph_cli.progress import PLAIN_LINE as LINE
from bimacs_taskgraph_cli.progress import CommandProgress
from bimacs_taskgraph_cli.taskgraph import app as taskgraph_app
from tests._tiny_bundle import tiny_run


def _console(terminal: bool) -> tuple[Console, io.StringIO]:
    buf = io.StringIO()
    return Console(file=buf, force_terminal=terminal, width=100), buf


def test_plain_lines_count_and_estimate_without_flooding():
    con, buf = _console(terminal=False)
    with CommandProgress(con) as prog:
        assert prog.mode == "plain"
        bar = prog.add_task("work", total=4)
        prog.update(bar, description="work [step 1 loss 0.5]")  # a description alone: no line
        prog.advance(bar)
        prog.note(bar, "work: second half")
        prog.update(bar, completed=4)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3, lines
    m = LINE.match(lines[0])
    assert m and (m["what"], m["done"], m["total"]) == ("work [step 1 loss 0.5]", "1", "4")
    assert "left]" in lines[0]  # an estimate while unfinished
    assert lines[1] == "work: second half"
    assert LINE.match(lines[2])["done"] == "4" and "left" not in lines[2]
    assert "\x1b" not in buf.getvalue()


def test_quiet_prints_nothing_and_a_terminal_gets_the_bar():
    con, buf = _console(terminal=True)
    with CommandProgress(con, quiet=True) as prog:
        bar = prog.add_task("work", total=2)
        prog.advance(bar, 2)
        prog.note(bar, "event")
    assert prog.mode == "quiet" and buf.getvalue() == ""
    with CommandProgress(con) as prog:
        assert prog.mode == "live"
        bar = prog.add_task("work", total=2)
        prog.advance(bar, 2)
    assert "2/2" in buf.getvalue() and "\x1b[" in buf.getvalue()  # rich's bar, coloured


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("progress")
    shards, run = tiny_run(root)
    lib = root / "promps.json"
    r = CliRunner().invoke(taskgraph_app, ["promps", "--demos", "2", "--out", str(lib), "-q"])
    assert r.exit_code == 0, r.output
    return {"rel": root / "rel", "ds": root / "ds", "sh": shards, "run": run, "lib": lib}


def _sweep(t: dict, o: Path) -> list[str]:
    """`taskgraph sweep` of a one-experiment config written into ``o``."""
    o.mkdir(parents=True, exist_ok=True)
    (o / "s.toml").write_text(f"""out = "out"\nmodels = ["decoder_only"]\nseeds = 1
[train]\nepochs = 1\nbatch_size = 16\nmax_steps_per_epoch = 1
[[experiment]]\nname = "e"\nshards = "{t['sh']}"\n""")
    return ["sweep", str(o / "s.toml")]


#: command -> (app, arguments given the tiny inputs and an output folder, a line it must print)
COMMANDS = {
    "synth": (bimacs_app, lambda t, o: ["synth", str(o), "--subjects", "1", "--takes", "1",
                                        "--tasks", "cooking"], "synth: takes"),
    "ingest": (bimacs_app, lambda t, o: ["ingest", str(t["rel"]), "--out", str(o), "-j", "1"],
               "ingest: takes"),
    "build-graphs": (bimacs_app, lambda t, o: ["build-graphs", str(t["ds"]), "--out", str(o),
                                               "--no-mirror"], "build-graphs synth/"),
    "export-lerobot": (bimacs_app, lambda t, o: ["export-lerobot", str(t["ds"]), "--out", str(o)],
                       "export synth/"),
    "promps": (taskgraph_app, lambda t, o: ["promps", "--task", "cooking", "--demos", "2",
                                            "--out", str(o / "p.json")],
               "promps: cooking demonstrations"),
    "cv": (taskgraph_app, lambda t, o: ["cv", "--shards", str(t["sh"]), "--out", str(o),
                                        "--model", "decoder_only", "--seeds", "1", "--epochs",
                                        "1", "--batch", "16", "--max-steps", "1"],
           "cv decoder_only | held out synth/subject_"),
    "train": (taskgraph_app, lambda t, o: ["train", "--shards", str(t["sh"]), "--out", str(o),
                                           "--model", "decoder_only", "--epochs", "1",
                                           "--batch", "16", "--max-steps", "1"],
              "decoder_only: done"),
    "sweep": (taskgraph_app, _sweep, "sweep e/decoder_only/"),
    "finetune": (taskgraph_app, lambda t, o: ["finetune", "--checkpoint", str(t["run"] / "final"),
                                              "--shards", str(t["sh"]), "--out", str(o),
                                              "--no-protocol", "--epochs", "1", "--batch", "16",
                                              "--max-steps", "1"], "finetune: done"),
    "plan-eval": (taskgraph_app, lambda t, o: ["plan-eval", "--policy", "expert", "--trials", "1",
                                               "--max-seconds", "5", "--library", str(t["lib"]),
                                               "--out", str(o)], "plan-eval clear_up: trials"),
}  # fmt: skip


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_long_command_prints_plain_progress_and_is_quiet_with_quiet(tiny, tmp_path, name):
    app, args, want = COMMANDS[name]
    r = CliRunner().invoke(app, args(tiny, tmp_path / "a"), env={"COLUMNS": "300"})
    assert r.exit_code == 0, r.output
    lines = [m for m in LINE.finditer(r.output) if m["what"].startswith(want)]
    assert lines, f"no progress line starting {want!r} in:\n{r.output}"
    assert lines[-1]["done"] == lines[-1]["total"]  # the last line says it finished
    assert "\x1b" not in r.output  # no bar control characters in a log
    q = CliRunner().invoke(app, [*args(tiny, tmp_path / "q"), "--quiet"], env={"COLUMNS": "300"})
    assert q.exit_code == 0, q.output
    assert not LINE.search(q.output), q.output
    assert want not in q.output


def test_a_piped_stderr_gets_plain_lines(tmp_path):
    """A real process whose stderr is a pipe, not CliRunner's capture."""
    cmd = [sys.executable, "-m", "bimacs_taskgraph_cli.taskgraph", "promps", "--task", "cooking",
           "--demos", "3", "--out", str(tmp_path / "p.json")]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    env.pop("FORCE_COLOR", None)
    env.pop("TTY_COMPATIBLE", None)
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
    done = [m["done"] for m in LINE.finditer(r.stderr)]
    assert done == ["1", "2", "3"], r.stderr
    assert "\x1b" not in r.stderr
    r = subprocess.run([*cmd, "--quiet"], capture_output=True, text=True, env=env, check=True)
    assert not LINE.search(r.stderr) and "ProMPs" in r.stderr  # the result still prints


def test_promps_one_demonstration_at_a_time_is_the_library_of_one_draw(tmp_path):
    """`taskgraph promps` (build_library) draws the demonstrations one by one for its progress;
    the library equals the one fitted from one draw of n demonstrations per task."""
    import numpy as np

    from tabletop_sim import promp_demos, robot_demonstrations
    from taskgraph_models.planning.library import ProMPLibrary

    out = tmp_path / "cli.json"
    args = ["promps", "--task", "cooking,clear_up", "--demos", "2", "--seed", "1",
            "--out", str(out)]
    assert CliRunner().invoke(taskgraph_app, [*args, "-q"]).exit_code == 0
    rng = np.random.default_rng(1)
    recs = [r for t in ("cooking", "clear_up") for r in robot_demonstrations(t, 2, rng)]
    ref = ProMPLibrary(n_dims=7, n_weights_per_dim=10).fit(promp_demos(recs))
    assert out.read_bytes() == ref.save(tmp_path / "ref.json").read_bytes()
