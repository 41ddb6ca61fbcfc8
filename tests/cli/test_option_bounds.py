"""Every numeric option of both command lines is bounded where it is parsed: an integer or
float option is a range (a value outside is a usage error naming the option, exit code 2),
with an upper bound unless the data bounds it (listed in :data:`DATA_BOUND`, each with the
check that refuses too large a value)."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from bimacs_taskgraph_cli import bimacs, taskgraph

APPS = {"bimacs": bimacs.app, "taskgraph": taskgraph.app}

#: options with no upper bound of their own: the data bounds them, and what refuses more
DATA_BOUND = {
    ("bimacs", "ingest", "--rows"): "table rows to list: more than the takes lists them all",
    ("bimacs", "build-graphs", "--rows"): "the same",
    ("taskgraph", "finetune", "--fit-takes"): "more than the subject's recordings is refused",
    ("taskgraph", "cv", "--later-takes"): "N not under every person's recordings is refused",
    ("taskgraph", "baselines", "--later-takes"): "the same fold check as cv's",
}

#: numeric options checked in code before any work instead of by the parser, and where
CHECKED_IN_CODE = {
    ("bimacs", "export-lerobot", "--fps"): "export_lerobot: finite, > 0 and at most MAX_FPS",
    ("bimacs", "show", "--frame"): "a frame outside the take (negative: from its end) is refused",
}


def _numeric() -> list[tuple[str, str, typer.core.click.Parameter]]:  # type: ignore[name-defined]
    found = []
    for cli, app in APPS.items():
        for name, cmd in typer.main.get_command(app).commands.items():  # type: ignore[attr-defined]
            for p in cmd.params:
                kind = p.type.name
                if kind in ("integer", "float", "int range", "float range"):
                    found.append((cli, name, p))
    return found


NUMERIC = _numeric()


def test_there_are_numeric_options_to_check():
    assert len(NUMERIC) > 12


@pytest.mark.parametrize("cli,name,param", NUMERIC,
                         ids=[f"{c} {n} {p.opts[0]}" for c, n, p in NUMERIC])  # fmt: skip
def test_every_numeric_option_is_a_range(cli, name, param):
    key = (cli, name, param.opts[0])
    if key in CHECKED_IN_CODE:
        assert param.type.name in ("integer", "float")
        return
    assert param.type.name.endswith("range"), f"{key}: no bounds"
    assert param.type.min is not None, f"{key}: no lower bound"
    assert param.type.max is not None or key in DATA_BOUND, f"{key}: no upper bound"


@pytest.mark.parametrize("cli,name,param", [x for x in NUMERIC if x[2].type.name.endswith("range")
                                            and x[2].type.min is not None],
                         ids=lambda x: getattr(x, "opts", [str(x)])[0])  # fmt: skip
def test_a_value_under_the_bound_is_one_usage_line(cli, name, param):
    below = param.type.min - 1
    required = []
    for p in typer.main.get_command(APPS[cli]).commands[name].params:  # type: ignore[attr-defined]
        if p.required:
            required += ["placeholder"] if p.param_type_name == "argument" else [p.opts[0], "x"]
    r = CliRunner().invoke(APPS[cli], [name, *required, param.opts[0], str(below)])
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert param.opts[0] in lines[0] or "Invalid value" in lines[0], lines


@pytest.mark.parametrize("speeds", ["0.0001", "1e6", "0", "nan", ",".join(["1.1"] * 9)])
def test_speed_factors_are_bounded_before_any_take_is_read(tmp_path, speeds):
    """A copy at speed s holds 1/s times the take's frames: 0.0001 grew memory past 4 GB; the
    dataset here does not even exist, so the check comes first."""
    r = CliRunner().invoke(bimacs.app, ["build-graphs", str(tmp_path / "nowhere"), "--out",
                                        str(tmp_path / "sh"), "--speeds", speeds])  # fmt: skip
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert "speed factors must be at most 8 numbers from 0.25 to 4" in lines[0]
    assert not (tmp_path / "sh").exists()
