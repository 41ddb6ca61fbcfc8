"""``taskgraph reproduce``: every config of ``configs/reproduce/`` parses and its ``--smoke``
form runs end to end and produces the table its ``[publish]`` names; a smoke run never writes
into ``docs/results/``; a full run publishes, with the provenance block at the top, into the
folder it is given; a bad config is one line naming the file and the key (exit 2), a failing
step one line naming the step (exit 1).

The smoke runs run each config's real commands as subprocesses, 10-100 s each on the 2-core
development machine (``docs/reproduce.md`` lists them). They are parametrised over the folder's
files, so a config added there is covered without editing this file. None is skipped: a config
whose smoke form does not run cannot be trusted to regenerate its table. The two slowest
(``SLOW``) are marked ``slow`` and those that read the real recordings ``real``, so that
``-m "not slow"`` keeps this file near 3 minutes when the others are not needed.
"""

from __future__ import annotations

import re
import struct
import zlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bimacs_taskgraph_cli.progress import PLAIN_LINE
from bimacs_taskgraph_cli.reproduce_config import (
    PUBLISH_ROOT,
    REPO,
    ReproduceConfigError,
    load_config,
    plan,
)
from bimacs_taskgraph_cli.taskgraph import app

CONFIGS = sorted((REPO / "configs" / "reproduce").glob("*.toml"))
#: configs whose smoke form takes over a minute here (marked slow; they run all the same)
SLOW = {"finetune", "robot_table2"}
#: configs whose smoke form reads the real recordings (../shared/data/real)
REAL = {"bench_ingest", "bench_relations", "bench_train_step"}


def _marked(path: Path) -> object:
    marks = [m for names, m in ((SLOW, pytest.mark.slow), (REAL, pytest.mark.real))
             if path.stem in names]  # fmt: skip
    return pytest.param(path, marks=marks, id=path.stem)


def _run(*args: str) -> tuple[int, list[str]]:
    """``taskgraph reproduce ARGS``: the exit code and the output's lines that are not the
    progress lines of the plain mode."""
    r = CliRunner().invoke(app, ["reproduce", *args])
    lines = [x for x in r.output.splitlines() if x.strip() and not PLAIN_LINE.match(x)]
    return r.exit_code, lines


def _snapshot(folder: Path) -> dict[str, int]:
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*")}


def _last_log(out: Path) -> str:
    """The end of the last step's log (what a failing smoke run shows)."""
    logs = sorted((out / "logs").glob("*.log"))
    return logs[-1].read_text()[-3000:] if logs else "no log"


def _png() -> bytes:
    """A valid 1 x 1 PNG."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00\x00")) + chunk(b"IEND", b""))  # fmt: skip


TABLE = "# The tiny table\n\n| a | b |\n|---|---:|\n| x | 1 |\n"


def _tiny(tmp_path: Path, extra: str = "", publish: str = "") -> Path:
    """A config of two python steps: one sleeps 1.2 s; one writes a table and a PNG (the
    PNG's bytes are in ``tmp_path/fig.bin``)."""
    (tmp_path / "fig.bin").write_bytes(_png())
    (tmp_path / "table.md").write_text(TABLE)
    write = ("import shutil, sys; shutil.copy(sys.argv[1], sys.argv[3]); "
             "shutil.copy(sys.argv[2], sys.argv[4])")  # fmt: skip
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(f"""title = "A tiny table"
about = "What it is."
[vars]
size = "big"
[smoke_vars]
size = "small"
[[step]]
name = "wait"
run = ["python", "-c", "import time; time.sleep(1.2)"]
[[step]]
name = "write {{size}}"
run = ["python", "-c", "{write}", "{tmp_path}/table.md", "{tmp_path}/fig.bin",
       "{{out}}/t.md", "{{out}}/f.png"]
{extra}
[publish]
name = "tiny"
table = "{{out}}/t.md"
figure = "{{out}}/f.png"
{publish}
""")
    return cfg


# --- (a) every config ---------------------------------------------------------------------


@pytest.mark.parametrize("config", CONFIGS, ids=[c.stem for c in CONFIGS])
def test_every_config_parses_and_plans_both_forms(config: Path, tmp_path: Path) -> None:
    """Fast: each config validates; both forms have steps of the toolkit, every placeholder
    filled; the smoke form is not the full one; the published name is the file's."""
    cfg = load_config(config)
    full, smoke = plan(cfg, tmp_path / "o", smoke=False), plan(cfg, tmp_path / "o", smoke=True)
    assert full and smoke
    for c in (*full, *smoke):
        assert c.argv[0] in ("bimacs", "taskgraph", "python"), c
        assert not any(re.search(r"\{\w+\}", a) for a in c.argv), c
    assert [c.argv for c in full] != [c.argv for c in smoke]
    assert cfg.publish.name == config.stem


def test_the_readme_has_a_block_for_every_config_that_writes_one() -> None:
    readme = (REPO / "README.md").read_text()
    writers = [c.stem for c in CONFIGS if load_config(c).publish.readme]
    assert {"mixed_loso", "robot_table2"} <= set(writers)
    for name in writers:
        assert readme.count(f"<!-- reproduce:{name}") == 1, name
        assert readme.count(f"<!-- /reproduce:{name} -->") == 1, name


def test_the_folder_holds_the_configs_the_docs_list() -> None:
    names = {c.stem for c in CONFIGS}
    assert {"mixed_loso", "encoders", "synthetic_variable_order", "finetune", "robot_table2",
            "bench_ingest", "bench_relations", "bench_train_step", "bench_planner"} <= names
    doc = (REPO / "docs" / "reproduce.md").read_text()
    assert all(f"configs/reproduce/{n}.toml" in doc for n in names)


@pytest.mark.parametrize("config", [_marked(c) for c in CONFIGS])
def test_the_smoke_form_runs_end_to_end(config: Path, tmp_path: Path) -> None:
    """Each config's --smoke form: every step runs (exit 0), the table the config publishes
    is produced, the page with its provenance is written into OUT/published only."""
    before = _snapshot(PUBLISH_ROOT)
    out = tmp_path / "out"
    code, lines = _run(str(config), "--smoke", "--out", str(out), "--quiet")
    assert code == 0, (lines, _last_log(out))
    cfg = load_config(config)
    table = Path(cfg.publish.table.replace("{out}", str(out)))
    assert table.is_file() and "|---" in table.read_text()
    page = (out / "published" / f"{config.stem}.md").read_text()
    assert page.startswith(f"# {cfg.title}\n") and "**A --smoke run**" in page
    assert f"taskgraph reproduce configs/reproduce/{config.name} --smoke" in page
    assert (out / "published" / f"{config.stem}.png").is_file() == (cfg.publish.figure is not None)
    assert _snapshot(PUBLISH_ROOT) == before  # (b): nothing written into docs/results/


# --- (b), (c): smoke never publishes; a full run publishes with its provenance -------------


def test_smoke_never_publishes_even_when_asked(tmp_path: Path) -> None:
    before = _snapshot(PUBLISH_ROOT)
    target = tmp_path / "results"
    code, lines = _run(str(_tiny(tmp_path)), "--smoke", "--publish", "--publish-to", str(target),
                       "--out", str(tmp_path / "w"))  # fmt: skip
    assert code == 0, lines
    assert not target.exists()
    assert _snapshot(PUBLISH_ROOT) == before
    page = (tmp_path / "w" / "published" / "tiny.md").read_text()
    assert "write small" in page and "write big" not in page  # the smoke form's variables
    assert "(not published)" in lines[-1]


def test_a_full_run_publishes_the_table_with_its_provenance_on_top(tmp_path: Path) -> None:
    config = _tiny(tmp_path)
    target = tmp_path / "results"
    code, lines = _run(str(config), "--publish-to", str(target), "--out", str(tmp_path / "w"))
    assert code == 0, lines
    assert str(target / "tiny.md") in lines[-1]
    page = (target / "tiny.md").read_text()
    assert (target / "tiny.png").read_bytes() == _png()
    assert page.startswith("# A tiny table\n") and "--smoke" not in page
    head, table = page.split("## The tiny table", 1)  # the table's heading, one level down
    assert table.strip() == TABLE.split("\n", 1)[1].strip()
    assert re.search(r"^\| date \| \d{4}-\d\d-\d\d \|$", head, re.M), head
    machine = re.search(r"^\| machine \| (.+) \|$", head, re.M)
    assert machine and re.search(r"\d+ CPUs; torch [\d.]+.*; (no GPU|.+)$", machine[1]), head
    assert f"| command | `taskgraph reproduce {config}` |" in head
    total = re.search(r"^\| wall time \| (\d+):(\d\d):(\d\d) \(the whole run, 2 steps\) \|$",
                      head, re.M)  # fmt: skip
    assert total and 3600 * int(total[1]) + 60 * int(total[2]) + int(total[3]) >= 1, head
    assert re.search(r"^\| wait \| `python -c .*time.sleep\(1.2\).*` \| 0:00:0[12] \|$", head,
                     re.M), head  # fmt: skip
    assert "| write big |" in head and "![tiny](tiny.png)" in head and "What it is." in head
    # the work folder's copy is the same page; a second full run (resuming) republishes
    assert (tmp_path / "w" / "published" / "tiny.md").read_text() == page
    code, lines = _run(str(config), "--publish-to", str(target), "--out", str(tmp_path / "w"))
    assert code == 0, lines
    again = (target / "tiny.md").read_text()  # it says that it measured only its own part
    assert re.search(r"^\| wall time \| \d+:\d\d:\d\d \(this invocation, 2 steps; it "
                     r"continued an earlier run in the same folder, whose finished work it "
                     r"skipped\) \|$", again, re.M), again  # fmt: skip


def test_a_full_run_writes_its_table_into_the_readme_block(tmp_path: Path) -> None:
    """With publish.readme a full run replaces the README's block between its markers (and
    nothing else) with the first table, the figure and links relative to the README; a smoke
    run leaves it; a README without the markers fails the run naming them."""
    config = _tiny(tmp_path, publish="readme = true")
    target, readme = tmp_path / "docs" / "results", tmp_path / "README.md"
    before, after = "# Project\n\nIntro.\n\n", "\n\n## More\n\nText.\n"
    readme.write_text(before + "<!-- reproduce:tiny -->\nold table\n<!-- /reproduce:tiny -->"
                      + after)  # fmt: skip
    args = ["--publish-to", str(target), "--readme", str(readme), "--out", str(tmp_path / "w")]
    code, lines = _run(str(config), "--smoke", *args[2:4], "--out", str(tmp_path / "s"))
    assert code == 0, lines
    assert "old table" in readme.read_text()  # a smoke run never writes it
    code, lines = _run(str(config), *args)
    assert code == 0, lines
    text = readme.read_text()
    assert text.startswith(before) and text.endswith(after) and "old table" not in text
    block = text[len(before):-len(after)]
    assert block.startswith("<!-- reproduce:tiny (written by `taskgraph reproduce ")
    assert block.endswith("<!-- /reproduce:tiny -->")
    assert "| a | b |\n|---|---:|\n| x | 1 |" in block
    assert "[docs/results/tiny.md](docs/results/tiny.md)" in block
    assert "![tiny](docs/results/tiny.png)" in block and "**A tiny table**" in block
    code, lines = _run(str(config), *args)  # a rerun replaces its own block again
    assert code == 0 and readme.read_text().count("<!-- reproduce:tiny") == 1, lines
    readme.write_text("# No markers\n")
    code, lines = _run(str(config), *args)
    assert code == 1 and "<!-- reproduce:tiny -->" in " ".join(lines), lines
    assert readme.read_text() == "# No markers\n"


def test_no_publish_keeps_the_page_in_the_work_folder(tmp_path: Path) -> None:
    target = tmp_path / "results"
    code, lines = _run(str(_tiny(tmp_path)), "--no-publish", "--publish-to", str(target),
                       "--out", str(tmp_path / "w"))  # fmt: skip
    assert code == 0, lines
    assert not target.exists() and (tmp_path / "w" / "published" / "tiny.md").is_file()


def test_each_repeats_a_step_over_its_lists_in_both_forms(tmp_path: Path) -> None:
    cfg = tmp_path / "each.toml"
    cfg.write_text("""title = "t"
[vars]
model = ["a", "b"]
task = ["x", "y"]
epochs = 8
[smoke_vars]
model = ["a"]
epochs = 1
[[step]]
name = "train {model}"
each = ["model"]
run = ["taskgraph", "train", "--model", "{model}", "--epochs", "{epochs}"]
smoke_args = ["--max-steps", 2]
[[step]]
each = ["model", "task"]
run = ["taskgraph", "plan-eval", "--out", "{out}/{model}/{task}"]
[[step]]
only = "smoke"
run = ["bimacs", "synth", "{out}/r"]
[publish]
name = "each"
table = "{out}/t.md"
""")
    code, lines = _run(str(cfg), "--dry-run", "--out", str(tmp_path / "o"))
    assert code == 0, lines
    o = tmp_path / "o"
    assert lines == [
        "taskgraph train --model a --epochs 8", "taskgraph train --model b --epochs 8",
        *(f"taskgraph plan-eval --out {o}/{m}/{t}" for m in "ab" for t in "xy"),
    ]  # fmt: skip
    code, lines = _run(str(cfg), "--dry-run", "--smoke", "--out", str(o))
    assert lines == ["taskgraph train --model a --epochs 1 --max-steps 2",
                     f"taskgraph plan-eval --out {o}/a/x", f"taskgraph plan-eval --out {o}/a/y",
                     f"bimacs synth {o}/r"]  # fmt: skip
    names = [c.name for c in plan(load_config(cfg), o, smoke=False)]
    assert names[:3] == ["train a", "train b", "taskgraph plan-eval (a, x)"]


# --- the work folder ------------------------------------------------------------------------


def test_a_smoke_run_starts_clean_and_refuses_a_folder_it_did_not_write(tmp_path: Path) -> None:
    config, out = _tiny(tmp_path), tmp_path / "w"
    assert _run(str(config), "--smoke", "--out", str(out))[0] == 0
    (out / "stale.txt").write_text("from the last smoke run")
    assert _run(str(config), "--smoke", "--out", str(out))[0] == 0
    assert not (out / "stale.txt").exists()
    # a full run does not reuse a smoke folder (its data would be the smoke's)
    code, lines = _run(str(config), "--out", str(out), "--no-publish")
    assert code == 2 and lines == [f"error: {out}: holds a --smoke run; give --out another folder"]
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "keep.txt").write_text("someone's")
    code, lines = _run(str(config), "--smoke", "--out", str(mine))
    assert code == 2 and len(lines) == 1 and str(mine) in lines[0], lines
    assert (mine / "keep.txt").read_text() == "someone's"


# --- (d) errors -----------------------------------------------------------------------------


def test_an_unknown_key_is_one_line_naming_the_file_and_key(tmp_path: Path) -> None:
    config = _tiny(tmp_path, extra='smok = ["x"]')  # a typo of smoke, in the last [[step]]
    code, lines = _run(str(config), "--smoke", "--out", str(tmp_path / "w"))
    assert code == 2, lines
    line = config.read_text().splitlines().index('smok = ["x"]') + 1
    assert lines == [f"error: {config}:{line}: step[1].smok: unknown key"]
    assert not (tmp_path / "w").exists()  # nothing ran


@pytest.mark.parametrize(
    ("text", "where", "problem"),
    [
        ('title = "t"\n[[step]]\nrun = ["taskgraph", "cv", "{nope}"]\n'
         '[publish]\nname = "n"\ntable = "{out}/t.md"\n', ":3: step[0].run[2]",
         "unknown placeholder {nope}; known: out, repo, shared"),
        ('title = "t"\n[vars]\nm = ["a"]\n[[step]]\nrun = ["taskgraph", "{m}"]\n'
         '[publish]\nname = "n"\ntable = "{out}/t.md"\n', ":5: step[0].run[1]",
         "{m} is a list: name it in the step's each"),
        ('title = "t"\n[[step]]\nrun = ["bash", "-c", "true"]\n'
         '[publish]\nname = "n"\ntable = "{out}/t.md"\n', ":3: step[0].run[0]",
         "'bash': a step runs bimacs, taskgraph, python"),
        ('title = "t"\n[[step]]\nrun = ["python"]\n', ": publish", "missing (a required key)"),
        ('title = "t"\n[smoke_vars]\nx = "1"\n[[step]]\nrun = ["python"]\n'
         '[publish]\nname = "n"\ntable = "{out}/t.md"\n', ":3: smoke_vars.x",
         "not a key of [vars] (none)"),
    ],
    ids=["placeholder", "list-outside-each", "program", "missing-publish", "smoke-var"],
)
def test_config_errors_name_the_file_line_and_key(
    tmp_path: Path, text: str, where: str, problem: str
) -> None:
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(ReproduceConfigError) as e:
        load_config(config)
    assert str(e.value) == f"{config}{where}: {problem}"
    code, lines = _run(str(config), "--dry-run")
    assert code == 2 and lines == [f"error: {e.value}"]


def test_a_failing_step_stops_the_run_with_one_line_naming_it(tmp_path: Path) -> None:
    config = tmp_path / "fails.toml"
    config.write_text(f"""title = "t"
[[step]]
name = "boom"
run = ["python", "-c", "import sys; print('the cause'); sys.exit(3)"]
[[step]]
name = "after"
run = ["python", "-c", "open('{tmp_path}/after', 'w')"]
[publish]
name = "fails"
table = "{{out}}/t.md"
""")
    out = tmp_path / "w"
    code, lines = _run(str(config), "--out", str(out), "--publish-to", str(tmp_path / "res"))
    assert code == 1, lines
    log = out / "logs" / "01-boom.log"
    assert len(lines) == 1 and lines[0].startswith("error: step 1/2 'boom' (python -c "), lines
    assert lines[0].endswith(f"sys.exit(3)') exited with code 3; its output: {log}"), lines
    assert "the cause" in log.read_text()
    assert not (tmp_path / "after").exists() and not (tmp_path / "res").exists()


def test_a_table_the_steps_did_not_produce_fails_the_run(tmp_path: Path) -> None:
    config = tmp_path / "none.toml"
    config.write_text('title = "t"\n[[step]]\nrun = ["python", "-c", "pass"]\n'
                      '[publish]\nname = "none"\ntable = "{out}/t.md"\n')  # fmt: skip
    code, lines = _run(str(config), "--out", str(tmp_path / "w"), "--publish-to",
                       str(tmp_path / "res"))  # fmt: skip
    assert code == 1 and lines == [f"error: {config}: publish: the steps did not produce "
                                   f"{tmp_path / 'w' / 't.md'}"]  # fmt: skip
    assert not (tmp_path / "res").exists()


def test_a_path_argument_is_expanded_like_a_shell_glob(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    for name in ("b.tar.xz", "a.tar.xz", "c.txt"):
        (data / name).write_text("")
    config = tmp_path / "glob.toml"
    config.write_text(f"""title = "t"
[vars]
data = "{data}"
[[step]]
run = ["bimacs", "ingest", "{{data}}/*.tar.xz", "--out", "{{out}}/d"]
[[step]]
run = ["python", "-c", "import sys; print(sys.argv[1:])", "*.tar.xz"]
[publish]
name = "glob"
table = "{{out}}/t.md"
""")
    code, lines = _run(str(config), "--dry-run", "--out", str(tmp_path / "o"))
    assert code == 0, lines
    assert lines[0] == f"bimacs ingest {data}/a.tar.xz {data}/b.tar.xz --out {tmp_path}/o/d"
    assert lines[1].endswith("'*.tar.xz'")  # not a path argument: passed as it is
    (data / "a.tar.xz").unlink()
    (data / "b.tar.xz").unlink()
    code, lines = _run(str(config), "--dry-run", "--out", str(tmp_path / "o"))
    assert code == 2 and lines == [f"error: step 'bimacs ingest': no file matches {data}/*.tar.xz"]
