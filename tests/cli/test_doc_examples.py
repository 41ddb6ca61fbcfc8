"""Every shell example of README.md and docs/*.md runs (the convention: README "Examples").

A fenced ``bash``/``console``/``sh`` block with a ``bimacs`` or ``taskgraph`` command is

* an example when the line before it is ``<!-- example -->``: its commands run in order, in
  process (CliRunner), in a fresh copy of a ``demo_out/`` that the session fixture makes with
  the data steps of the Makefile's ``demo`` recipe (its ``bimacs`` commands, read from the
  Makefile; its other commands must be examples of the README), each must exit 0;
* not run when the line before it is ``<!-- example: not run: REASON -->``: :data:`NOT_RUN`
  lists it with the same reason;
* a synopsis when the line before it is ``<!-- synopsis -->`` or every command in it has a
  placeholder; a concrete command in an unmarked block fails the test.

The only change made to a command is appending the options of :data:`TINY` for its
subcommand (click takes an option's last value), so that budgets stay tiny.
"""

from __future__ import annotations

import glob
import re
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bimacs_taskgraph_cli.bimacs import app as bimacs_app
from bimacs_taskgraph_cli.taskgraph import app as taskgraph_app
from tests.conftest import REPO

APPS = {"bimacs": bimacs_app, "taskgraph": taskgraph_app}
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

#: (program, subcommand) -> options appended to every run of it: tiny budgets, nothing else
TINY: dict[tuple[str, str], list[str]] = {
    ("bimacs", "synth"): ["--subjects", "2", "--takes", "1", "--tasks", "clear_up"],
    ("bimacs", "ingest"): ["--jobs", "1"],
    ("bimacs", "build-graphs"): ["--H", "3", "--S", "5", "--P", "2"],
    ("taskgraph", "cv"): ["--seeds", "1", "--epochs", "1", "--max-steps", "2", "--batch", "16"],
    ("taskgraph", "train"): ["--epochs", "1", "--max-steps", "2", "--batch", "16"],
    ("taskgraph", "finetune"): ["--epochs", "1", "--max-steps", "2", "--batch", "16",
                                "--seeds", "1"],
    ("taskgraph", "promps"): ["--demos", "2"],
    ("taskgraph", "robot-demos"): ["--n", "1"],
    ("taskgraph", "plan-eval"): ["--trials", "1", "--max-seconds", "8"],
}  # fmt: skip

#: (doc, first line of the block) -> why it does not run here; the doc's marker says the same
NOT_RUN: dict[tuple[str, str], str] = {
    ("README.md", "bimacs ingest ../shared/data/real/*.tar.xz --out data/real"):
        "the real recordings take minutes here (tests/pipeline/test_ingest_real.py ingests "
        "them) and the KIT release zips are not on this machine",
    ("docs/planning.md", "taskgraph promps --task cooking,clear_up --demos 15 --out promps.json"
                         "   # robot ProMP library"):
        "needs a trained BUNDLE; README's second example runs these commands on demo_out",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/shards/mixed --out "
                        "runs/cv_mixed"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/shards/mixed --out "
                        "runs/cv_mixed_reg"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/shards/mixed --out "
                        "runs/cv_mixed_reg2"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", """echo '{"preprocess": {"enabled": ["background", "outliers", "gaps", """
                        """"smooth", "resample"],"""):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/shards/zed --out "
                        "runs/cv_zed"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/shards/opti --out "
                        "runs/cv_opti"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/synth/shards --out "
                        "runs/cv_synth_clear2"):
        "the two-seed synthetic clear-up comparison (12 runs) takes 48 minutes",
    ("docs/results.md", "bimacs synth runs/synth/release && bimacs ingest runs/synth/release "
                        "--out runs/synth/dataset"):
        "the measured synthetic run of docs/results.md (default sizes, 8 epochs) takes hours",
    ("docs/results.md", "for m in mpnn decoder_only transformer lagamtzis; do for task in "
                        "clear_up cooking; do"):
        "needs the Table II bundles of scripts/robot_table2.sh (hours on CPU); README's "
        "second example runs plan-eval on demo_out",
    ("docs/results.md", "for m in mpnn lagamtzis transformer decoder_only; do"):
        "the Table II bundles take 30-60 min of CPU each (scripts/robot_table2.sh)",
    ("docs/results.md", "for m in lagamtzis transformer decoder_only; do"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", 'OUT=runs/T2_dreher MODELS="dreher" EPOCHS=8 STEPS= TRIALS=10 '
                        "OMP_NUM_THREADS=1 bash scripts/robot_table2.sh"):
        "the Table II bundles take 30-60 min of CPU each (scripts/robot_table2.sh)",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph cv --shards runs/shards/mixed --out "
                        "runs/cv_mixed_do2"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "for F in zed/subject_2 zed/subject_3; do"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/results.md", "for F in optitrack/subject_0 optitrack/subject_1 zed/subject_2 "
                        "zed/subject_3; do"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/sweeps.md", "make demo  # demo_out/shards: 3 subjects, cooking + clear_up"):
        "12 training jobs and a Ray start take minutes here; tests/sweep/test_local.py runs "
        "sweep, --resume and its table on tiny shards",
    ("docs/sweeps.md", "taskgraph sweep configs/kit_single_task.toml --executor ray"):
        "needs the KIT shards of configs/kit_single_task.toml",
    ("docs/sweeps.md", "#!/bin/bash"): "needs a SLURM cluster",
    ("docs/results.md", "OMP_NUM_THREADS=1 taskgraph train --shards runs/shards/mixed --out "
                        "runs/s20/rot_s6 --model mpnn"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/training.md", "taskgraph baselines --shards runs/shards/mixed --out runs/s17/baselines"):
        "needs the mixed real shards of docs/results.md (runs/shards/mixed)",
}  # fmt: skip
#: docs whose blocks are listed in NOT_RUN without a marker yet (edited on another branch)
MARKS_PENDING: set[str] = set()

_FENCE = re.compile(
    r"(?:^<!-- (?P<mark>synopsis|example(?:: not run: (?P<reason>.*?))?) -->\n)?"
    r"^```(?P<lang>bash|console|sh|shell)\n(?P<body>.*?)^```",
    re.M | re.S,
)
_COMMENT = re.compile(r"(?:^|\s)#.*$")  # as the shell: a word that starts with #
_ENV = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=\S*$")
_CALL = re.compile(r"(?:^|&&|;)\s*(?:[A-Za-z_][A-Za-z0-9_]*=\S*\s+)*(?:bimacs|taskgraph)\b")
_PLACEHOLDER = re.compile(r"\[|\||\.\.\.|\b[A-Z][A-Z0-9_]+\b")


@dataclass(frozen=True)
class Block:
    doc: str  # relative to the repository
    line: int
    lang: str
    body: str
    mark: str | None  # "example", "example: not run: ...", "synopsis" or None
    reason: str | None

    @property
    def key(self) -> tuple[str, str]:
        return self.doc, self.body.splitlines()[0].rstrip("\\").strip()

    def lines(self) -> list[str]:
        """Command lines: continuations joined, console prompts kept only."""
        joined = re.sub(r"\\\n\s*", " ", self.body).splitlines()
        if self.lang == "console":
            joined = [x[2:] for x in joined if x.startswith("$ ")]
        return [x for x in joined if x.strip()]

    def calls(self) -> list[tuple[dict[str, str], list[str]]]:
        """(environment, argv) of every command, ``&&`` chains split."""
        out = []
        for line in self.lines():
            for part in _COMMENT.sub("", line).split("&&"):
                argv = shlex.split(part)
                env = {}
                while argv and _ENV.match(argv[0]):
                    k, v = argv.pop(0).split("=", 1)
                    env[k] = v
                if argv:
                    out.append((env, argv))
        return out

    def where(self) -> str:
        return f"{self.doc}:{self.line}"


def blocks() -> list[Block]:
    """Every fenced shell block of the docs that calls bimacs or taskgraph."""
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in _FENCE.finditer(text):
            b = Block(path.relative_to(REPO).as_posix(), text[: m.start("lang")].count("\n") + 1,
                      m["lang"], m["body"], m["mark"], m["reason"])  # fmt: skip
            if any(_CALL.search(x) for x in b.lines()):
                out.append(b)
    return out


def is_synopsis(b: Block) -> bool:
    """Every bimacs/taskgraph command line holds a placeholder (comments aside)."""
    calls = [_COMMENT.sub("", x) for x in b.lines() if _CALL.search(x)]
    return all(_PLACEHOLDER.search(_ENV_PREFIX.sub("", c)) for c in calls)


_ENV_PREFIX = re.compile(r"^\s*(?:[A-Za-z_][A-Za-z0-9_]*=\S*\s+)+")

EXAMPLES = [b for b in blocks() if b.mark == "example"]


def test_every_block_is_an_example_not_run_or_a_synopsis():
    seen = set()
    for b in blocks():
        if b.mark in ("example", "synopsis"):
            continue
        if b.reason is not None or (b.mark is None and b.doc in MARKS_PENDING and
                                    b.key in NOT_RUN):  # fmt: skip
            assert b.key in NOT_RUN, f"{b.where()}: marked not run; list it in NOT_RUN"
            if b.reason is not None:
                assert b.reason == NOT_RUN[b.key], f"{b.where()}: the reasons differ"
            seen.add(b.key)
            continue
        assert is_synopsis(b), (
            f"{b.where()}: a concrete command in an unmarked block; mark it <!-- example --> "
            "or <!-- example: not run: REASON -->"
        )
    assert seen == set(NOT_RUN), f"listed in NOT_RUN but not found: {set(NOT_RUN) - seen}"
    assert EXAMPLES, "no runnable example found"


def test_the_classification_rejects_a_concrete_unmarked_command():
    concrete = Block("x.md", 1, "bash", "taskgraph cv --shards runs/s --out runs/cv\n", None, None)
    synopsis = Block("x.md", 1, "bash", "taskgraph cv --shards SHARDS [--seeds 4]\n", None, None)
    env = Block("x.md", 1, "bash", "OMP_NUM_THREADS=1 taskgraph cv --out o\n", None, None)
    assert not is_synopsis(concrete) and is_synopsis(synopsis) and not is_synopsis(env)
    chained = Block("x.md", 1, "console", "$ A=1 bimacs synth o && bimacs ingest o \\\n"
                    "    --out d  # note\nsome output\n", None, None)  # fmt: skip
    assert chained.calls() == [({"A": "1"}, ["bimacs", "synth", "o"]),
                               ({}, ["bimacs", "ingest", "o", "--out", "d"])]  # fmt: skip


def _makefile_demo() -> list[list[str]]:
    """The bimacs/taskgraph commands of the Makefile's ``demo`` recipe, with DEMO=demo_out."""
    text = (REPO / "Makefile").read_text()
    recipe = re.search(r"^demo:.*?\n((?:\t.*\n)+)", text, re.M)
    assert recipe, "Makefile: no demo recipe"
    body = re.sub(r"\\\n\s*", " ", recipe[1]).replace("$(VENV)/bin/", "").replace("$(DEMO)",
                                                                                  "demo_out")
    return [shlex.split(x) for x in body.splitlines() if x.strip()]


def _run(argv: list[str], env: dict[str, str], where: str) -> None:
    prog, *args = argv
    assert prog in APPS, f"{where}: only bimacs and taskgraph commands run here, not {prog}"
    args = [a for x in args for a in (sorted(glob.glob(x)) or [x] if "*" in x else [x])]
    sub = next((a for a in args if not a.startswith("-")), "")
    extra = TINY.get((prog, sub), [])
    r = CliRunner().invoke(APPS[prog], [*args, *extra, "--quiet"] if _quiet(prog, sub)
                           else [*args, *extra], env={"COLUMNS": "200", **env})  # fmt: skip
    assert r.exit_code == 0, f"{where}: `{shlex.join(argv)}` exited {r.exit_code}:\n{r.output}"


def _quiet(prog: str, sub: str) -> bool:
    """Whether the command has --quiet (the test silences progress, not results)."""
    return (prog, sub) in {("bimacs", "ingest"), ("bimacs", "build-graphs"),
                           ("bimacs", "export-lerobot"), ("taskgraph", "cv"),
                           ("taskgraph", "train"), ("taskgraph", "finetune"),
                           ("taskgraph", "promps"), ("taskgraph", "plan-eval")}  # fmt: skip


@pytest.fixture(scope="session")
def demo_out(tmp_path_factory) -> Path:
    """The data steps of ``make demo`` (its recipe's bimacs commands, TINY appended):
    ``<root>/demo_out``."""
    root = tmp_path_factory.mktemp("demo")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        for argv in _makefile_demo():
            if argv[0] == "bimacs":
                _run(argv, {}, "Makefile demo")
    return root / "demo_out"


def test_the_rest_of_make_demo_is_a_readme_example():
    readme = [argv for b in EXAMPLES if b.doc == "README.md" for _, argv in b.calls()]
    rest = [argv for argv in _makefile_demo() if argv[0] != "bimacs"]
    assert rest and all(argv in readme for argv in rest), rest


@pytest.mark.parametrize("block", EXAMPLES, ids=[b.where() for b in EXAMPLES])
def test_example_runs(block, demo_out, tmp_path, monkeypatch):
    shutil.copytree(demo_out, tmp_path / "demo_out", symlinks=True)
    monkeypatch.chdir(tmp_path)
    calls = block.calls()
    assert calls, f"{block.where()}: an example without a command"
    for env, argv in calls:
        _run(argv, env, block.where())
