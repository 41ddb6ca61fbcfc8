"""Recipes and the settings options: what the plain commands run with, every field reachable
from the command line, ``--config`` and ``--set``, and no stale reuse of a run folder."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any

import pydantic
import pytest
import typer
from typer.main import get_command
from typer.testing import CliRunner

from bimacs_pipeline.config_io import to_dict
from bimacs_taskgraph_cli.settings_options import field_options, settings_options
from bimacs_taskgraph_cli.taskgraph import app
from taskgraph_models.models import make_config
from taskgraph_models.models.configuration import DecoderConfig
from taskgraph_models.planning.planner import PlannerConfig
from taskgraph_models.recipes import (
    PAPER_DECODER,
    RECIPES,
    SECTIONS,
    Settings,
    SettingsError,
    check_value,
    override,
    resolve,
)
from taskgraph_models.training import cv as cv_module
from taskgraph_models.training.trainer import TrainConfig
from tests._synth import synth_shards

#: a model small enough for a run of a few seconds (set through --set like a user would)
TINY = ["--set", "model.d_mp=16", "--set", "decoder.d_ff=16", "--set", "decoder.mlp_hidden=16",
        "--set", "decoder.motion_hidden=8"]  # fmt: skip
QUICK = ["--epochs", "1", "--max-steps", "2", "--batch", "16"]


def _capture_cv(monkeypatch) -> dict[str, Any]:
    """Replace the training grid of `taskgraph cv` by a recorder of what it was given."""
    seen: dict[str, Any] = {}

    def fake(store, names, out, **kw):
        import pandas as pd

        seen.update(kw, names=names)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.md").write_text("recorded\n")
        return pd.DataFrame([{"model": names[0]}])

    monkeypatch.setattr(cv_module, "cross_validate", fake)
    monkeypatch.setattr("bimacs_pipeline.graphs.read_store", lambda *a, **k: None)
    monkeypatch.setattr(cv_module, "n_runs", lambda *a, **k: 1)
    return seen


@pytest.mark.parametrize("name", list(RECIPES))
def test_plain_cv_runs_the_declared_recipe_field_by_field(name, monkeypatch, tmp_path):
    """`taskgraph cv` with no setting option is the default recipe; `--recipe paper` the
    paper's: every TrainConfig field, the decoder overrides, the seeds and the ensemble."""
    seen = _capture_cv(monkeypatch)
    args = ["cv", "--shards", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]
    r = CliRunner().invoke(app, args + ([] if name == "default" else ["--recipe", name]))
    assert r.exit_code == 0, r.output
    declared = RECIPES[name].settings
    got = seen["cfg"]
    for f in dataclasses.fields(TrainConfig):
        assert getattr(got, f.name) == getattr(declared.train, f.name), f.name
    assert seen["model_overrides"] == declared.model_overrides()
    assert seen["seeds"] == tuple(range(declared.seeds)) and seen["ensemble"] == declared.ensemble
    assert seen["recipe"] == name and seen["settings"] == declared.to_dict()


def test_the_recipes_are_what_they_say():
    """default: the measured regulariser and the timing prior, auto device, four seeds scored as
    an ensemble; paper: the paper's training, decoder and planner."""
    d = RECIPES["default"].settings
    assert d.train == TrainConfig(translate_m=0.05) and d.train.device == "auto"
    assert dict(d.decoder) == {"dropout": 0.1, "scene_drop": 0.5, "timing_prior": True,
                               "successor_prior": True}
    assert (d.seeds, d.ensemble) == (4, True)
    p = RECIPES["paper"].settings
    assert p.train == TrainConfig.paper()
    assert (p.train.class_weights, p.train.mse_space, p.train.schedule, p.train.epochs) == (
        True, "standardised", "constant", 20)  # fmt: skip
    dec = make_config("mpnn", **p.model_overrides()).decoder
    for k, v in PAPER_DECODER.items():
        assert getattr(dec, k) == v, k
    assert not (dec.copy_skip or dec.copy_gate or dec.motion_residual or dec.detach_stages)
    assert p.planner == PlannerConfig(break_idle_deadlock=False)
    assert (p.seeds, p.ensemble) == (4, False)


def _other_value(section: str, name: str, default: Any) -> Any:
    """A valid value of the field that differs from ``default``."""
    hint = typing.get_type_hints(SECTIONS[section], include_extras=True)[name]
    base = typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint
    for lit in (hint, base, *typing.get_args(hint)):
        if typing.get_origin(lit) is typing.Literal:
            return next(c for c in typing.get_args(lit) if c != default)
    if isinstance(default, bool):
        return not default
    candidates = ["cpu", "skill", 3, 0.5, 0.25, 2, 1, 0.01]
    if isinstance(default, int | float):
        candidates = [default + 1, default / 2, *candidates]
    for c in candidates:
        if c == default:
            continue
        try:  # the field's annotation and the whole config's own checks
            v = check_value(section, name, c, "test")
            override(Settings(), {f"{section}.{name}": v}, "test")
        except SettingsError:
            continue
        if v != default:
            return v
    raise AssertionError(f"no other value found for {section}.{name}")


_probe = typer.Typer()


@_probe.command("dump")
@settings_options(sections=("train", "decoder", "planner"), report=("seeds", "ensemble"))
def _dump(out: Path, settings: Settings) -> None:
    out.write_text(json.dumps(settings.to_dict()))


@_probe.command("other")
def _other() -> None:  # a second command, so that the probe's commands are named
    pass


def _fields() -> list[tuple[str, str]]:
    return [(s, f.name) for s in SECTIONS for f in dataclasses.fields(SECTIONS[s])]


@pytest.mark.parametrize(("section", "name"), _fields())
def test_every_field_is_an_option_and_a_set_key(section, name, tmp_path):
    """Each TrainConfig, DecoderConfig and PlannerConfig field: its option and `--set KEY=V`
    give it a value other than the recipe's, and the resolved settings carry it."""
    (opt,) = [o for o in field_options(("train", "decoder", "planner"))
              if o.key == f"{section}.{name}"]  # fmt: skip
    default = Settings() if section == "decoder" else RECIPES["default"].settings
    base = (RECIPES["default"].settings.decoder.get(name, getattr(DecoderConfig(), name))
            if section == "decoder" else getattr(getattr(default, section), name))  # fmt: skip
    value = _other_value(section, name, base)
    out = tmp_path / "s.json"
    if opt.is_bool:
        flag = opt.names[0].split("/")[0 if value else 1]
        by_option = [flag]
    else:
        by_option = [opt.flag, str(value)]
    for args in (by_option, ["--set", f"{section}.{name}={value}"]):
        r = CliRunner().invoke(_probe, ["dump", str(out), *args])
        assert r.exit_code == 0, (args, r.output)
        got = json.loads(out.read_text())
        assert got[section][name] == (to_dict(value) if dataclasses.is_dataclass(value)
                                      else value), args  # fmt: skip


def test_the_commands_carry_every_field_and_declare_no_default_of_their_own():
    """train, cv, finetune, sweep and plan-eval take the fields' options; the options that set
    settings all default to "not given" (the recipe decides)."""
    commands = get_command(app).commands
    wanted = {
        "train": ("train", "decoder"), "cv": ("train", "decoder"), "finetune": ("train",),
        "sweep": ("train", "decoder"), "plan-eval": ("planner",),
    }  # fmt: skip
    excluded = {"cv": {"train.seed"}, "finetune": {"train.seed"},
                "sweep": {"train.seed", "train.threads"}}  # fmt: skip
    for command, sections in wanted.items():
        params = {p.name: p for p in commands[command].params}
        for o in field_options(sections, excluded.get(command, ())):
            assert o.param in params, (command, o.key)
            assert params[o.param].default is None, (command, o.key)
        for p in ("recipe", "set_"):
            assert p in params and params[p].default is None, (command, p)
    for command in ("train", "cv"):  # no option of the old hand-written set is left over
        names = {n for p in commands[command].params for n in p.opts}
        assert "--paper-settings" not in names


def test_config_file_then_set_then_options(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('recipe = "paper"\nseeds = 2\n[train]\nlr = 0.002\nepochs = 3\n'
                   '[decoder]\nscene_drop = 0.2\n')  # fmt: skip
    s = resolve(None, cfg, ["train.epochs=5"], {"train.lr": 0.003})
    assert s.recipe == "paper" and s.seeds == 2
    assert (s.train.lr, s.train.epochs, s.train.class_weights) == (0.003, 5, True)
    assert s.decoder["scene_drop"] == 0.2 and s.decoder["copy_gate"] is False
    assert resolve("default", cfg).recipe == "default"  # --recipe wins over the file's


@pytest.mark.parametrize(("args", "message"), [
    (["--set", "decoder.foo=1"], "--set decoder.foo=1: unknown key decoder.foo; decoder keys:"),
    (["--set", "train.epochs=0"], "--set train.epochs=0: train.epochs = '0': Input should be"),
    (["--set", "nonsense"], "--set 'nonsense': give KEY=VALUE"),
    (["--set", "trian.lr=1"], "unknown section in 'trian.lr'"),
    (["--decoder-scene-drop", "1.5"], "--decoder-scene-drop 1.5: decoder.scene_drop = '1.5': "
                                      "Input should be less than 1"),
    (["--select-on", "bogus"], "--select-on bogus: select_on 'bogus': one of loss, skill"),
    (["--device", "tpu"], "--device tpu: train.device = 'tpu': String should match"),
    (["--recipe", "papr"], "--recipe 'papr': unknown recipe; known: default, paper"),
    (["--planner-k", "0"], "--planner-k 0: planner.k = '0': Input should be greater than or "
                           "equal to 1"),
])  # fmt: skip
def test_a_bad_setting_is_one_line_naming_it(args, message, tmp_path):
    r = CliRunner().invoke(_probe, ["dump", str(tmp_path / "s.json"), *args])
    assert r.exit_code == 1 and isinstance(r.exception, SettingsError), r.output
    assert message in str(r.exception) and "\n" not in str(r.exception)
    # through the real command line: exit code 2 and the same line on stderr
    r = CliRunner().invoke(app, ["cv", "--shards", str(tmp_path), "--out", str(tmp_path / "o"),
                                 *args])  # fmt: skip
    if args[0] != "--planner-k":  # a planner option is plan-eval's, not cv's
        assert r.exit_code == 2 and message in " ".join(r.output.split()), r.output


def test_a_bad_config_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nlr = 'fast'\n")
    with pytest.raises(SettingsError, match=rf"^{bad}: train\.lr = 'fast': Input should be"):
        resolve(None, bad)
    bad.write_text("[train\n")
    with pytest.raises(SettingsError, match=rf"^{bad}: not valid TOML"):
        resolve(None, bad)
    with pytest.raises(pydantic.ValidationError):  # the annotation bounds are pydantic's
        pydantic.TypeAdapter(TrainConfig).validate_python({"warmup": 1.0})


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return synth_shards(tmp_path_factory.mktemp("settings"), 2, 2, 3)


def _cv(shards: Path, out: Path, *extra: str) -> typer.testing.Result:
    return CliRunner().invoke(app, ["cv", "--shards", str(shards), "--out", str(out),
                                    "--model", "decoder_only", "--seeds", "1", *QUICK, *TINY,
                                    *extra])  # fmt: skip


#: a setting changed, and what the refusal then names
CHANGES = [
    (["--set", "decoder.scene_drop=0.2"], "model_overrides.decoder.scene_drop (0.5 there, 0.2 "
                                          "asked)"),
    (["--translate-m", "0.01"], "train.translate_m (0.05 there, 0.01 asked)"),
    (["--recipe", "paper"], "recipe (default there, paper asked)"),
]  # fmt: skip


def test_cv_into_an_old_out_with_another_setting_is_not_the_old_result(shards, tmp_path):
    """The same command again reuses its finished runs; a changed model override, training
    field or recipe into the same folder is refused naming what differs (nothing reused or
    overwritten), and runs into a new folder."""
    out = tmp_path / "cv"
    r = _cv(shards, out)
    assert r.exit_code == 0, r.output
    first = (out / "results.csv").read_text()
    r = _cv(shards, out)
    assert r.exit_code == 0 and (out / "results.csv").read_text() == first, r.output
    assert r.output.count(": skipped") == 2, r.output  # both folds' runs, not retrained
    for change, differs in CHANGES:
        r = _cv(shards, out, *change)
        assert r.exit_code == 2, (change, r.output)
        line = " ".join(r.output.split())
        assert "holds another run" in line and differs in line, line
        assert (out / "results.csv").read_text() == first  # the old tables are not overwritten
    r = _cv(shards, tmp_path / "cv2", "--recipe", "paper")
    assert r.exit_code == 0, r.output
    job = json.loads(next((tmp_path / "cv2").rglob("job.json")).read_text())
    assert job["recipe"] == "paper" and job["train"]["class_weights"] is True
    assert (tmp_path / "cv2" / "results.csv").read_text() != first


def test_train_resumes_only_the_same_model_overrides(shards, tmp_path):
    """`train` into a folder holding a run with other model overrides is refused (the job
    record), and so is the library's train_run on a last/ of another model config."""
    from bimacs_pipeline.graphs import read_store
    from taskgraph_models.data import loso_takes
    from taskgraph_models.training.identity import StaleRunError
    from taskgraph_models.training.trainer import train_run

    out = tmp_path / "run"
    args = ["train", "--shards", str(shards), "--out", str(out), "--model", "decoder_only",
            "--epochs", "2", "--max-steps", "2", "--batch", "16", "--quiet", *TINY]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, [*args, "--set", "decoder.dropout=0.3"])
    assert r.exit_code == 2 and "model_overrides.decoder.dropout" in r.output, r.output
    # below the job record: train_run itself compares the model config of last/
    (out / "job.json").unlink()
    (out / "metrics.json").unlink()
    store = read_store(shards)
    tr, _ = loso_takes(store, None)
    cfg = RECIPES["default"].settings.train
    cfg = dataclasses.replace(cfg, epochs=2, max_steps_per_epoch=2, batch_size=16)
    tiny = {"d_mp": 16, "decoder": {"d_ff": 16, "mlp_hidden": 16, "motion_hidden": 8,
                                    "dropout": 0.3}}  # fmt: skip
    with pytest.raises(StaleRunError, match="model config differ"):
        train_run(store, tr, tr[:0], "decoder_only", out, cfg, model_overrides=tiny)


def test_a_finished_run_reruns_from_its_job_record(shards, tmp_path):
    """`taskgraph train --config RUN/job.json --out NEW` reruns the run exactly: the same model,
    held-out subject, settings and, on this CPU, the same metrics."""
    out = tmp_path / "run"
    subject = "synth/subject_1"
    r = CliRunner().invoke(app, ["train", "--shards", str(shards), "--out", str(out),
                                 "--model", "decoder_only", "--test-subject", subject,
                                 "--epochs", "1", "--max-steps", "2", "--batch", "16",
                                 "--seed", "3", "--quiet", *TINY])  # fmt: skip
    assert r.exit_code == 0, r.output
    again = tmp_path / "again"
    r = CliRunner().invoke(app, ["train", "--config", str(out / "job.json"), "--out", str(again),
                                 "--quiet"])  # fmt: skip
    assert r.exit_code == 0, r.output
    a, b = (json.loads((d / "job.json").read_text()) for d in (out, again))
    for k in ("model", "subject", "seed", "train", "model_overrides", "recipe",
              "shards_fingerprint"):  # fmt: skip
        assert a[k] == b[k], k
    ma, mb = (json.loads((d / "metrics.json").read_text())["test"] for d in (out, again))
    assert ma == mb and b["subject"] == subject and b["seed"] == 3
