"""One error face for both command lines (``bimacs_taskgraph_cli.errors``), checked on every
registered command of ``bimacs`` and ``taskgraph``: a missing input is one stderr line naming
the path and exit code 2, so is a bad option value; a bug is one line ``internal error`` with
the ``--debug`` hint and exit code 3; ``--debug`` lets the exception itself through.

The commands come from the apps themselves, so a new command is covered (and must get a case
in :data:`MISSING` or a place in :data:`NO_INPUT`)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from bimacs_pipeline.errors import BimacsError, InputError, UnknownNameError
from bimacs_pipeline.graphs.config import GraphConfig, WindowSpec
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.io import atomic_write_bytes, naming_target, reading
from bimacs_pipeline.preprocess.standardise import Standardiser
from bimacs_pipeline.synth import SynthConfig, generate
from bimacs_pipeline.vocab import DEFAULT_VOCABULARY, resolve_task
from bimacs_taskgraph_cli import bimacs, taskgraph
from bimacs_taskgraph_cli.errors import error_line, is_user_error
from bimacs_taskgraph_cli.progress import PLAIN_LINE
from taskgraph_models.bundle import Bundle
from taskgraph_models.models import build_model

APPS: dict[str, typer.Typer] = {"bimacs": bimacs.app, "taskgraph": taskgraph.app}

#: commands that read no file or folder the user names: no case of a missing input
NO_INPUT = {
    ("bimacs", "synth"), ("bimacs", "schemas"),
    ("taskgraph", "version"), ("taskgraph", "models"), ("taskgraph", "promps"),
    ("taskgraph", "robot-demos"),
}  # fmt: skip

#: a command line per command whose input ``{missing}`` does not exist (``{out}``: a fresh
#: output folder); the one error line must name ``{missing}``
MISSING: dict[tuple[str, str], list[str]] = {
    ("bimacs", "ingest"): ["{missing}", "--out", "{out}"],
    ("bimacs", "build-graphs"): ["{missing}", "--out", "{out}"],
    ("bimacs", "stats"): ["{missing}"],
    ("bimacs", "validate"): ["{missing}"],
    ("bimacs", "show"): ["{missing}", "take_0", "--out", "{out}/x.png"],
    ("bimacs", "export-lerobot"): ["{missing}", "--out", "{out}"],
    ("taskgraph", "cv"): ["--shards", "{missing}", "--out", "{out}"],
    ("taskgraph", "baselines"): ["--shards", "{missing}"],
    ("taskgraph", "evaluate"): ["--shards", "{missing}", "--bundle", "{missing}/final",
                                "--test-subject", "synth/subject_1"],
    ("taskgraph", "train"): ["--shards", "{missing}", "--out", "{out}"],
    ("taskgraph", "finetune"): ["--checkpoint", "{missing}", "--shards", "{missing}",
                                "--out", "{out}"],
    ("taskgraph", "export"): ["--checkpoint", "{missing}", "--out", "{out}"],
    ("taskgraph", "collect-eval"): ["{missing}"],
    ("taskgraph", "plan-eval"): ["--policy", "expert", "--library", "{missing}/promps.json",
                                 "--out", "{out}"],
    ("taskgraph", "sweep"): ["{missing}/sweep.toml"],
    ("taskgraph", "reproduce"): ["{missing}/config.toml", "--out", "{out}"],
}  # fmt: skip


def _commands() -> list[tuple[str, str]]:
    return [(cli, name) for cli, app in APPS.items()
            for name in typer.main.get_command(app).commands]  # type: ignore[attr-defined]  # fmt: skip


COMMANDS = _commands()
IDS = [f"{cli} {name}" for cli, name in COMMANDS]


def _invoke(cli: str, args: list[str]) -> Any:
    return CliRunner().invoke(APPS[cli], args)


def _lines(text: str) -> list[str]:
    return [x for x in text.splitlines() if x.strip()]


def _params(cli: str, name: str) -> list[Any]:
    return typer.main.get_command(APPS[cli]).commands[name].params  # type: ignore[attr-defined]


def _required(cli: str, name: str) -> list[str]:
    """Placeholder values for the command's required parameters (paths that do not exist:
    the cases below fail before any is read)."""
    argv: list[str] = []
    for p in _params(cli, name):
        if not p.required:
            continue
        if p.param_type_name == "argument":
            argv.append("placeholder")
        else:
            argv += [p.opts[0], "placeholder"]
    return argv


_TYPED = {"integer", "float", "choice", "integer range", "float range"}


def _bad_value(cli: str, name: str) -> tuple[list[str], str]:
    """The command line of a bad option value (its first option of a checked type given
    ``not-a-value``), and the option the error must name; ``--no-such-option`` where the
    command has no such option."""
    for p in _params(cli, name):
        if p.param_type_name == "option" and not p.is_flag and p.type.name in _TYPED:
            return [*_required(cli, name), p.opts[0], "not-a-value"], p.opts[0]
    return [*_required(cli, name), "--no-such-option"], "--no-such-option"


def _command_info(cli: str, name: str) -> typer.models.CommandInfo:
    for info in APPS[cli].registered_commands:
        if (info.name or info.callback.__name__.lower().replace("_", "-")) == name:
            return info
    raise AssertionError(f"{cli} {name}: not registered")


def _raising(monkeypatch: pytest.MonkeyPatch, cli: str, name: str, error: BaseException) -> None:
    """Make the command raise ``error`` as soon as it runs; its parameters stay as they are
    (``functools.wraps``: typer reads the signature and the annotations of the original)."""
    info = _command_info(cli, name)
    original: Callable[..., Any] = info.callback  # type: ignore[assignment]

    @functools.wraps(original)
    def broken(*args: Any, **kwargs: Any) -> Any:
        raise error

    monkeypatch.setattr(info, "callback", broken)


def test_every_command_has_a_missing_input_case_or_reads_no_file():
    """The table and the exemptions cover exactly the registered commands (a new command
    fails here until it gets a case in MISSING or, reading no file, a place in NO_INPUT)."""
    assert not set(COMMANDS) - set(MISSING) - NO_INPUT, "commands without a case"
    assert set(MISSING) | NO_INPUT <= set(COMMANDS), "cases of commands that do not exist"
    assert not set(MISSING) & NO_INPUT


@pytest.mark.parametrize("command", [c for c in COMMANDS if c not in NO_INPUT],
                         ids=[i for c, i in zip(COMMANDS, IDS) if c not in NO_INPUT])  # fmt: skip
def test_a_missing_input_is_one_line_naming_it(command, tmp_path):
    cli, name = command
    missing, out = tmp_path / "nowhere", tmp_path / "out"
    args = [a.format(missing=missing, out=out) for a in MISSING[command]]
    r = _invoke(cli, [name, *args])
    lines = _lines(r.stderr)
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert str(missing) in lines[0], r.stderr
    assert "internal error" not in lines[0]


@pytest.mark.parametrize("command", COMMANDS, ids=IDS)
def test_a_bad_option_value_is_one_line_naming_the_option(command):
    cli, name = command
    argv, option = _bad_value(cli, name)
    r = _invoke(cli, [name, *argv])
    lines = _lines(r.stderr)
    assert r.exit_code == 2, r.output
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert option in lines[0] and f"{cli} {name} --help" in lines[0], r.stderr


@pytest.mark.parametrize("command", COMMANDS, ids=IDS)
def test_a_bug_is_one_line_with_the_debug_hint(command, monkeypatch):
    cli, name = command
    _raising(monkeypatch, cli, name, RuntimeError("boom\nsecond line"))
    r = _invoke(cli, [name, *_required(cli, name)])
    lines = _lines(r.stderr)
    assert r.exit_code == 3, r.output
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("error: internal error: RuntimeError: boom second line")
    assert f"`{cli} --debug {name} ...`" in lines[0]
    assert "Traceback" not in r.output


@pytest.mark.parametrize("command", COMMANDS, ids=IDS)
def test_debug_lets_the_bug_through(command, monkeypatch):
    cli, name = command
    _raising(monkeypatch, cli, name, RuntimeError("boom"))
    r = _invoke(cli, ["--debug", name, *_required(cli, name)])
    assert r.exit_code == 1 and isinstance(r.exception, RuntimeError), r.output
    assert str(r.exception) == "boom" and "internal error" not in r.output


@pytest.mark.parametrize("cli", list(APPS))
@pytest.mark.parametrize(
    "error,code,text",
    [
        (BimacsError("/data/x.json: not valid JSON"), 2, "error: /data/x.json: not valid JSON"),
        (InputError("--fps -1: a frame rate must be > 0"), 2, "error: --fps -1: a frame rate"),
        (UnknownNameError("unknown task 'nope'; known: cooking"), 2,
         "error: unknown task 'nope'; known: cooking"),
        (FileNotFoundError(2, "No such file or directory", "/data/gone"), 2,
         "error: /data/gone: No such file or directory"),
        (PermissionError(13, "Permission denied", "/data/ro"), 2,
         "error: /data/ro: Permission denied"),
        (FileNotFoundError("/data/gone.parquet"), 2,  # as pyarrow raises it: no errno, no name
         "error: /data/gone.parquet: no such file or folder"),
        # no global catch of these: a bug stays a bug
        (ValueError("bad"), 3, "error: internal error: ValueError: bad"),
        (KeyError("k"), 3, "error: internal error: KeyError: 'k'"),
        (FloatingPointError("nan"), 3, "error: internal error: FloatingPointError: nan"),
        (OSError("no path involved"), 3, "error: internal error: OSError: no path involved"),
    ],
    ids=["bimacs-error", "input-error", "unknown-name", "not-found", "permission",
         "not-found-unnamed", "value",
         "key", "floating-point", "os-without-path"],
)  # fmt: skip
def test_what_counts_as_the_users(cli, error, code, text, monkeypatch):
    """The mapping itself, on the first command of either CLI that takes a file."""
    name = next(n for c, n in COMMANDS if c == cli and (c, n) in MISSING)
    _raising(monkeypatch, cli, name, error)
    r = _invoke(cli, [name, *_required(cli, name)])
    lines = _lines(r.stderr)
    assert r.exit_code == code, r.output
    assert len(lines) == 1 and lines[0].startswith(text), r.stderr


@pytest.mark.parametrize("cli", list(APPS))
def test_a_closed_output_ends_quietly_with_the_pipe_code(cli, monkeypatch):
    """`... | head` closing the pipe is no bug: exit code 141, nothing on stderr."""
    name = next(n for c, n in COMMANDS if c == cli and (c, n) in MISSING)
    _raising(monkeypatch, cli, name, BrokenPipeError(32, "Broken pipe"))
    r = _invoke(cli, [name, *_required(cli, name)])
    assert r.exit_code == 141 and not _lines(r.stderr), r.output


def test_help_into_a_closed_pipe_is_quiet():
    """The real thing: a command's help written into a pipe whose reader has gone (closed
    before the command has imported, so its first write meets the closed pipe)."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "bimacs_taskgraph_cli.taskgraph", "cv",
                          "--help"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)  # fmt: skip
    p.stdout.close()
    err = p.stderr.read()
    # 141 from the commands' handler; 1 where typer's click meets the pipe first (its own
    # quiet handling of EPIPE); never the bug line
    assert p.wait(timeout=120) in (1, 141), err
    assert "internal error" not in err and "Traceback" not in err and "Broken" not in err, err


def test_usage_errors_of_the_global_options_and_unknown_commands_are_one_line():
    for cli in APPS:
        for argv, named in ((["--no-such-option"], "--no-such-option"), (["no-such"], "no-such")):
            r = _invoke(cli, argv)
            lines = _lines(r.stderr)
            assert r.exit_code == 2 and len(lines) == 1, r.output
            assert lines[0].startswith("error: ") and named in lines[0]
        r = _invoke(cli, [])  # no arguments: the help, as before
        assert r.exit_code == 2 and "Usage" in r.output and "error:" not in r.output


def test_library_errors_keep_their_old_types():
    """The user-facing errors raised where ``ValueError``/``KeyError`` were are still those."""
    with pytest.raises(KeyError) as e:
        resolve_task("nope")
    assert isinstance(e.value, BimacsError) and str(e.value).startswith("unknown task 'nope'")
    assert is_user_error(e.value) and error_line(e.value) == str(e.value)
    with pytest.raises(ValueError, match="speed factors"):
        GraphConfig(speeds=(0.0,))
    assert not is_user_error(OSError("no path")) and is_user_error(OSError(2, "x", "/p"))


# -- no message names a temporary file ------------------------------------------------------


def test_an_atomic_write_names_its_target_not_the_temporary(tmp_path):
    (tmp_path / "taken").mkdir()  # a folder where the file goes: the rename fails
    with pytest.raises(IsADirectoryError) as e:
        atomic_write_bytes(tmp_path / "taken", b"x")
    assert e.value.filename == str(tmp_path / "taken") and ".tmp-" not in error_line(e.value)
    (tmp_path / "file").write_text("x")  # a file where the folder goes
    with pytest.raises(OSError) as e:
        atomic_write_bytes(tmp_path / "file" / "a.json", b"x")
    assert ".tmp-" not in error_line(e.value) and str(tmp_path / "file") in error_line(e.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "taken"]  # nothing left


def test_naming_target_maps_a_file_inside_the_temporary_folder(tmp_path):
    tmp, target = tmp_path / ".out.tmp-1", tmp_path / "out"
    with pytest.raises(FileNotFoundError) as e, naming_target(target, tmp):
        (tmp / "sub" / "f.bin").read_bytes()
    assert e.value.filename == str(target / "sub" / "f.bin")
    with pytest.raises(FileNotFoundError) as e, naming_target(target, tmp):
        (tmp_path / "elsewhere").read_bytes()  # not the temporary's: untouched
    assert e.value.filename == str(tmp_path / "elsewhere")


def test_a_corrupt_table_is_an_input_error_naming_it(tmp_path):
    bad = tmp_path / "t.parquet"
    bad.write_bytes(b"PAR1 not really")
    with (pytest.raises(InputError, match=r"t\.parquet: not a readable Parquet table") as e,
          reading(bad, "Parquet table")):  # fmt: skip
        pq.read_table(bad)
    assert isinstance(e.value, ValueError)
    with pytest.raises(FileNotFoundError) as nf, reading(tmp_path / "gone", "Parquet table"):
        pq.read_table(tmp_path / "gone")  # pyarrow's own names no file: now it does
    assert nf.value.filename == str(tmp_path / "gone")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("face")
    generate(root / "rel", SynthConfig(subjects=1, takes=1, tasks=("task_1_k_cooking",)))
    ingest([root / "rel"], root / "ds", name="synth", jobs=1)
    return root / "ds"


def _one_line(r: Any) -> str:
    """The one error line of a command that fails after its progress lines (plain ones: the
    runner's stderr is no terminal)."""
    lines = [x for x in _lines(r.stderr) if not PLAIN_LINE.match(x)]
    assert r.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


def test_commands_writing_below_a_file_name_the_target(dataset, tmp_path):
    (tmp_path / "a_file").write_text("not a folder")
    r = _invoke("bimacs", ["export-lerobot", str(dataset), "--out", str(tmp_path / "a_file/lr")])
    line = _one_line(r)
    assert str(tmp_path / "a_file" / "lr") in line and ".export-" not in line
    (tmp_path / "sh").mkdir()
    (tmp_path / "sh" / "parquet").write_text("a file where the shard tables go")
    r = _invoke("bimacs", ["build-graphs", str(dataset), "--out", str(tmp_path / "sh"), "-q",
                           "--no-mirror"])  # fmt: skip
    line = _one_line(r)
    assert str(tmp_path / "sh" / "parquet") in line and ".building-" not in line
    assert ".old-" not in line


def test_export_below_a_file_names_the_bundle_not_its_temporary(tmp_path):
    window = WindowSpec(H=4, S=5, P=3, n_past=4)
    model = build_model("decoder_only", d_mp=16, window=window, decoder={"d_ff": 16})
    norm = Standardiser(mean=(0.0, 0.0, -1.0), std=(0.3, 0.3, 0.3))
    ck = Bundle("decoder_only", model, DEFAULT_VOCABULARY, norm, GraphConfig(window))
    ck.save_pretrained(tmp_path / "ck")
    (tmp_path / "a_file").write_text("not a folder")
    r = _invoke("taskgraph", ["export", "--checkpoint", str(tmp_path / "ck"), "--out",
                              str(tmp_path / "a_file" / "b")])  # fmt: skip
    line = _one_line(r)
    assert str(tmp_path / "a_file" / "b") in line and ".tmp-" not in line
