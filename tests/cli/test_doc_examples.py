"""Every shell example of README.md and docs/*.md runs (the convention: README "Examples").

A fenced ``bash``/``console``/``sh`` block with a ``bimacs`` or ``taskgraph`` command is

* an example when the line before it is ``<!-- example -->``: its commands run in order, in
  process (CliRunner), in a fresh copy of a ``demo_out/`` that the session fixture makes with
  the data steps of the Makefile's ``demo`` recipe (its ``bimacs`` commands, read from the
  Makefile; its other commands must be examples of the README), each must exit 0. Lines
  that are not ``bimacs``/``taskgraph`` commands (``mkdir``, a here-document that writes a
  file, ``python - <<'EOF'``) run with bash in the same folder, each run of them between two
  commands as one script (``set -euo pipefail``; ``python`` is the interpreter running the
  tests), and must exit 0 too; such a line may not itself run ``bimacs`` or ``taskgraph``
  (only the in-process runs get the tiny budgets);
* not run when the line before it is ``<!-- example: not run: REASON -->``: :data:`NOT_RUN`
  lists it with the same reason;
* a synopsis when the line before it is ``<!-- synopsis -->`` or every command in it has a
  placeholder; a concrete command in an unmarked block fails the test.

The only change made to a command is appending the options of :data:`TINY` for its
subcommand (click takes an option's last value), so that budgets stay tiny.
"""

from __future__ import annotations

import glob
import os
import re
import shlex
import shutil
import subprocess
import sys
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
    ("docs/results.md", "bimacs synth runs/synth/release && bimacs ingest runs/synth/release "
                        "--out runs/synth/dataset"):
        "the two-seed synthetic clear-up comparison (12 runs) takes 48 minutes",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/mixed_loso.toml"):
        "a full reproduce run trains for hours on CPU; tests/cli/test_reproduce.py runs its smoke "
        "form",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/later_takes.toml"):
        "a full reproduce run trains for hours on CPU; tests/cli/test_reproduce.py runs its smoke "
        "form",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/encoders.toml"):
        "a full reproduce run trains for hours on CPU; tests/cli/test_reproduce.py runs its smoke "
        "form",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/synthetic_variable_order.toml"):
        "a full reproduce run trains for hours on CPU; tests/cli/test_reproduce.py runs its smoke "
        "form",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/finetune.toml"):
        "a full reproduce run trains for hours on CPU; tests/cli/test_reproduce.py runs its smoke "
        "form",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/robot_table2.toml"):
        "a full reproduce run trains for hours on CPU; tests/cli/test_reproduce.py runs its smoke "
        "form",
    ("docs/results.md", "taskgraph reproduce configs/reproduce/bench_ingest.toml"):
        "the benchmarks take minutes of both cores and write docs/results/",
    ("docs/results.md", "for m in mpnn lagamtzis transformer decoder_only; do"):
        "the Table II bundles take 30-60 min of CPU each (scripts/robot_table2.sh)",
    ("docs/results.md", "for m in lagamtzis transformer decoder_only; do"):
        "the measured real-data runs of docs/results.md take hours on CPU",
    ("docs/sweeps.md", "make demo  # demo_out/shards: 3 subjects, cooking + clear_up"):
        "12 training jobs and a Ray start take minutes here; tests/sweep/test_local.py runs "
        "sweep, --resume and its table on tiny shards",
    ("docs/sweeps.md", "taskgraph sweep configs/kit_single_task.toml --executor ray"):
        "needs the KIT shards of configs/kit_single_task.toml",
    ("docs/sweeps.md", "#!/bin/bash"): "needs a SLURM cluster",
    ("docs/training.md", "taskgraph baselines --shards runs/shards/mixed --out runs/baselines"):
        "needs the mixed real shards of docs/results.md (runs/shards/mixed)",
}  # fmt: skip
#: docs whose blocks are listed in NOT_RUN without a marker yet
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
#: a here-document's start (``<<EOF``, ``<<'EOF'``, ``<<-"EOF"``): its word ends the body
_HEREDOC = re.compile(r"<<(-?)\s*(['\"]?)([A-Za-z_][A-Za-z0-9_]*)\2")
#: bimacs or taskgraph run from inside a shell line (after ``;``, ``|``, ``(``, ``do`` ...)
_NESTED_CALL = re.compile(
    r"(?:^|[;&|(`]|\b(?:do|then|else)\b)\s*(?:[A-Za-z_][A-Za-z0-9_]*=\S*\s+)*"
    r"(?:bimacs|taskgraph)\b"
)

Call = tuple[dict[str, str], list[str]]  # (environment, argv) of one bimacs/taskgraph command


def _is_call(line: str) -> bool:
    """A command line that runs bimacs or taskgraph (a here-document never is one)."""
    return "\n" not in line and _CALL.search(line) is not None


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
        """Command lines: continuations joined, console prompts kept only; a line that opens a
        here-document is one line with its body and terminator (``\\n``-joined)."""
        if self.lang == "console":
            joined = re.sub(r"\\\n\s*", " ", self.body).splitlines()
            return [x[2:] for x in joined if x.startswith("$ ") and x[2:].strip()]
        raw, out, i = self.body.splitlines(), [], 0
        while i < len(raw):
            line, i = raw[i], i + 1
            while line.endswith("\\") and i < len(raw):
                line, i = line[:-1] + " " + raw[i].lstrip(), i + 1
            if m := _HEREDOC.search(_COMMENT.sub("", line)):
                ends = [j for j in range(i, len(raw))
                        if (raw[j].lstrip("\t") if m[1] else raw[j]) == m[3]]  # fmt: skip
                end = ends[0] if ends else len(raw) - 1  # unterminated: bash says so
                line, i = "\n".join([line, *raw[i : end + 1]]), end + 1
            if line.strip():
                out.append(line)
        return out

    def steps(self) -> list[Call | str]:
        """The block in order: every bimacs/taskgraph command as (environment, argv), ``&&``
        chains split; each run of other lines as one shell script."""
        out: list[Call | str] = []
        for line in self.lines():
            if _is_call(line):
                out.extend(_split(line))
            elif out and isinstance(out[-1], str):
                out[-1] += "\n" + line
            else:
                out.append(line)
        return out

    def calls(self) -> list[Call]:
        """(environment, argv) of every bimacs/taskgraph command line, ``&&`` chains split."""
        return [step for step in self.steps() if not isinstance(step, str)]

    def where(self) -> str:
        return f"{self.doc}:{self.line}"


def _split(line: str) -> list[Call]:
    """(environment, argv) of each command of a command line, ``&&`` chains split."""
    out = []
    for part in _COMMENT.sub("", line).split("&&"):
        argv = shlex.split(part)
        env = {}
        while argv and _ENV.match(argv[0]):
            k, v = argv.pop(0).split("=", 1)
            env[k] = v
        if argv:
            out.append((env, argv))
    return out


def blocks() -> list[Block]:
    """Every fenced shell block of the docs that calls bimacs or taskgraph."""
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in _FENCE.finditer(text):
            b = Block(path.relative_to(REPO).as_posix(), text[: m.start("lang")].count("\n") + 1,
                      m["lang"], m["body"], m["mark"], m["reason"])  # fmt: skip
            if any(_is_call(x) for x in b.lines()):
                out.append(b)
    return out


def is_synopsis(b: Block) -> bool:
    """Every bimacs/taskgraph command line holds a placeholder (comments aside)."""
    calls = [_COMMENT.sub("", x) for x in b.lines() if _is_call(x)]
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


def test_shell_lines_and_here_documents_run_with_bash_in_the_example_folder(tmp_path, monkeypatch):
    body = ("mkdir -p r/a  # a release by hand\ncat > r/a/f.json <<'EOF'\n[1,\n"
            " bimacs ingest x\nEOF\nbimacs ingest r --out d\npython - <<EOF\nimport sys\n"
            "open('py.txt', 'w').write(sys.executable)\nEOF\n")  # fmt: skip
    b = Block("x.md", 1, "bash", body, None, None)
    assert b.steps() == [
        "mkdir -p r/a  # a release by hand\ncat > r/a/f.json <<'EOF'\n[1,\n bimacs ingest x\nEOF",
        ({}, ["bimacs", "ingest", "r", "--out", "d"]),
        "python - <<EOF\nimport sys\nopen('py.txt', 'w').write(sys.executable)\nEOF",
    ]
    assert b.calls() == [({}, ["bimacs", "ingest", "r", "--out", "d"])]  # the body is text
    monkeypatch.chdir(tmp_path)
    first, _, last = b.steps()
    _shell(str(first), "x.md:1")
    assert (tmp_path / "r/a/f.json").read_text() == "[1,\n bimacs ingest x\n"
    _shell(str(last), "x.md:1")  # `python` is the interpreter of the tests
    assert Path((tmp_path / "py.txt").read_text()).parent == Path(sys.executable).parent
    with pytest.raises(AssertionError, match="exited 1"):
        _shell("true\nfalse\ntouch never", "x.md:1")  # set -e: the first failure ends it
    assert not (tmp_path / "never").exists()
    assert _shell_problem("for m in a b; do taskgraph train --out $m; done") is not None
    assert _shell_problem("ls | bimacs ingest -") is not None
    assert _shell_problem("cat > f <<EOF\ntaskgraph train is text here\nEOF") is None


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
    assert prog in APPS, (
        f"{where}: only bimacs and taskgraph commands run in process, not {prog} (put other "
        "commands on lines of their own: they run with bash)"
    )
    args = [a for x in args for a in (sorted(glob.glob(x)) or [x] if "*" in x else [x])]
    sub = next((a for a in args if not a.startswith("-")), "")
    extra = TINY.get((prog, sub), [])
    r = CliRunner().invoke(APPS[prog], [*args, *extra, "--quiet"] if _quiet(prog, sub)
                           else [*args, *extra], env={"COLUMNS": "200", **env})  # fmt: skip
    assert r.exit_code == 0, f"{where}: `{shlex.join(argv)}` exited {r.exit_code}:\n{r.output}"


def _shell_problem(script: str) -> str | None:
    """Why an example's shell lines may not run, or None: one that runs bimacs or taskgraph
    (``for ...; do taskgraph ...``) would escape the tiny budgets. Here-document bodies are
    text, not commands."""
    lines = Block("", 0, "bash", script + "\n", None, None).lines()
    for head in (x.split("\n", 1)[0] for x in lines):
        if _NESTED_CALL.search(_COMMENT.sub("", head)):
            return (f"the shell line {head.strip()!r} runs bimacs or taskgraph; give each such "
                    "command a line of its own")  # fmt: skip
    return None


def _shell(script: str, where: str) -> None:
    """An example's lines between two commands, run with bash in the current folder, with the
    folder of the interpreter that runs the tests first on PATH (``python`` is that one)."""
    problem = _shell_problem(script)
    assert problem is None, f"{where}: {problem}"
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    r = subprocess.run(["bash", "-c", "set -euo pipefail\n" + script], cwd=Path.cwd(),
                       env={**os.environ, "PATH": path}, capture_output=True, text=True,
                       timeout=600, check=False)  # fmt: skip
    assert r.returncode == 0, (
        f"{where}: the shell lines exited {r.returncode}:\n{script}\n{r.stdout}{r.stderr}"
    )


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
    assert block.calls(), f"{block.where()}: an example without a command"
    for step in block.steps():
        if isinstance(step, str):
            _shell(step, block.where())
        else:
            _run(step[1], step[0], block.where())
