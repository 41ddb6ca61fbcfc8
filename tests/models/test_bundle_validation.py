"""Tampered bundles are refused with one BundleError naming the file and the field, before
anything large is allocated; checksums catch truncated and bit-flipped weights; non-finite
weights are neither written nor loaded; training stops at the first non-finite loss."""

from __future__ import annotations

import resource
import shutil
import time
from dataclasses import replace
from pathlib import Path

import orjson
import pytest
import torch

from bimacs_pipeline.graphs import read_store
from bimacs_pipeline.io import sha256_file
from taskgraph_models.bundle import Bundle, BundleError, load_optimizer_state
from taskgraph_models.data import loso_takes
from taskgraph_models.training.trainer import TrainConfig, TrainingDivergedError, train_run
from tests._tiny_bundle import TINY, tiny_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return tiny_run(tmp_path_factory.mktemp("bv"))


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit(bundle: Path, edit) -> None:
    d = orjson.loads((bundle / "config.json").read_bytes())
    edit(d)
    (bundle / "config.json").write_bytes(orjson.dumps(d))


def _set(*keys_value):
    *keys, value = keys_value

    def edit(d: dict) -> None:
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return edit


def _drop(*keys):
    def edit(d: dict) -> None:
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]

    return edit


# (edit of config.json, what the one-line message must say after "config.json: ")
CONFIG_CASES = {
    "window H 1e7": (_set("model_config", "window", "H", 10**7), r"model_config\.window.*1000"),
    "window H float": (_set("model_config", "window", "H", 4.0), r"model_config\.window\.H"),
    "window P 0": (_set("model_config", "window", "P", 0), r"model_config\.window"),
    "n_past negative": (_set("model_config", "window", "n_past", -3), r"window"),
    "d_mp string": (_set("model_config", "d_mp", "16"), r"model_config\.d_mp: .*integer"),
    "d_mp huge": (_set("model_config", "d_mp", 10**9), r"model_config\.d_mp: .*4096"),
    "d_mp odd heads": (_set("model_config", "d_mp", 18), r"builds no mpnn model.*divisible"),
    "too many parameters": (
        lambda d: d["model_config"].update(d_mp=4096, block_hidden=4096),
        r"parameters, more than",
    ),
    "K huge": (_set("model_config", "K", 10**6), r"model_config\.K: .*256"),
    "dropout 1": (_set("model_config", "decoder", "dropout", 1.0), r"decoder\.dropout"),
    "timing table huge": (
        _set("model_config", "decoder", "timing_frames", 10**7), r"decoder\.timing_frames"
    ),
    "rope_base NaN (null)": (_set("model_config", "rope_base", None), r"rope_base"),
    "vocab sizes inconsistent": (_set("model_config", "vocab", "n_actions", 3), r"model sized"),
    "std 0": (_set("standardiser", "std", [0.0, 1.0, 1.0]), r"standardiser\.std\.0"),
    "std NaN (null)": (_set("standardiser", "std", [None, 1.0, 1.0]), r"standardiser\.std\.0"),
    "std two entries": (_set("standardiser", "std", [1.0, 1.0]), r"standardiser\.std"),
    "mean huge": (_set("standardiser", "mean", [1e300, 0.0, 0.0]), r"standardiser\.mean\.0"),
    "unknown model": (_set("model", "gpt"), r"model: unknown model 'gpt'"),
    "model missing": (_drop("model"), r"unknown model None"),
    "format version 1": (_set("format_version", 1), r"bundle format version 1"),
    "format version string": (_set("format_version", "3"), r"bundle format version '3'"),
    "extra key": (_set("surprise", 1), r"surprise: unknown key"),
    "extra model key": (_set("model_config", "surprise", 1), r"model_config\.surprise"),
    "d_mp missing": (_drop("model_config", "d_mp"), r"model_config\.d_mp: missing"),
    "decoder field missing": (
        _drop("model_config", "decoder", "scene_drop"),
        r"model_config\.decoder\.scene_drop: missing",
    ),
    "vocabulary not a list": (_set("vocabulary", "actions", "idle"), r"vocabulary\.actions"),
    "graph config window": (_set("graph_config", "window", "H", 9), r"graph config window"),
    "graph config zeta string": (
        _set("graph_config", "relation_settings", "default_zeta_m", "x"),
        r"graph_config\.relation_settings\.default_zeta_m",
    ),
    "profile stages null": (
        _set("graph_config", "preprocess", "by_profile", "zed", "enable", None),
        r"by_profile\['zed'\]\.enable: a list of stage names",
    ),
    "checksum malformed": (_set("sha256", "model.safetensors", "abc"), r"sha256"),
    "metrics string": (_set("metrics", "a_next", "high"), r"metrics\.a_next"),
}


@pytest.mark.parametrize("case", list(CONFIG_CASES))
def test_tampered_config_is_refused_fast_naming_the_field(run, tmp_path, case):
    edit, match = CONFIG_CASES[case]
    b = _copy(run[1] / "final", tmp_path / "b")
    _edit(b, edit)
    rss, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter()
    with pytest.raises(BundleError, match=r"config\.json: .*" + match) as e:
        Bundle.from_pretrained(b)
    assert time.perf_counter() - t0 < 5.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 200_000  # KiB
    assert str(b) in str(e.value) and "\n" not in str(e.value)


def test_config_json_not_json(run, tmp_path):
    b = _copy(run[1] / "final", tmp_path / "b")
    raw = (b / "config.json").read_bytes()
    for data in (raw[: len(raw) // 2], b"", b"[1, 2]", b'{"format_version": NaN}', b"\xff\xfe"):
        (b / "config.json").write_bytes(data)
        with pytest.raises(BundleError, match=r"config\.json: (not valid JSON|not a bundle|bundl)"):
            Bundle.from_pretrained(b)


@pytest.mark.parametrize("name", ["model.safetensors", "optimizer.safetensors"])
def test_checksums_catch_truncated_and_flipped_files(run, tmp_path, name):
    src = run[1] / "last"  # a training checkpoint: both files
    for how in ("truncate", "flip", "delete", "append"):
        b = _copy(src, tmp_path / how)
        f = b / name
        data = bytearray(f.read_bytes())
        if how == "truncate":
            f.write_bytes(data[: len(data) - 7])
        elif how == "flip":
            data[len(data) // 2] ^= 0x10
            f.write_bytes(bytes(data))
        elif how == "append":
            f.write_bytes(bytes(data) + b"\0")
        else:
            f.unlink()
        with pytest.raises(BundleError, match=rf"{name}: (checksum mismatch|missing)") as e:
            Bundle.from_pretrained(b)
        assert "re-export" in str(e.value) or how == "delete"


@pytest.mark.parametrize("name", ["model.safetensors", "optimizer.safetensors"])
def test_unlisted_weight_file_is_refused(run, tmp_path, name):
    b = _copy(run[1] / "last", tmp_path / "b")
    _edit(b, _drop("sha256", name))
    with pytest.raises(BundleError, match=rf"{name}: not listed in config\.json's sha256"):
        Bundle.from_pretrained(b)


def _rehash(b: Path) -> None:
    _edit(b, _set("sha256", "model.safetensors", sha256_file(b / "model.safetensors")))


def test_corrupt_safetensors_with_a_matching_checksum_is_a_bundle_error(run, tmp_path):
    """A tamperer who also rewrites the checksum: the header must still be read safely."""
    b = _copy(run[1] / "final", tmp_path / "b")
    f = b / "model.safetensors"
    raw = f.read_bytes()
    for data in (raw[:100], raw[:7], b"", b"\xff" * 8 + raw[8:], raw[:8] + b"[" + raw[9:]):
        f.write_bytes(data)
        _rehash(b)
        with pytest.raises(BundleError, match=r"model\.safetensors: not a readable safetensors"):
            Bundle.from_pretrained(b)


def test_non_finite_weights_are_neither_loaded_nor_written(run, tmp_path):
    from safetensors.torch import load_file, save_file

    b = _copy(run[1] / "final", tmp_path / "b")
    state = load_file(b / "model.safetensors")
    key = sorted(state)[0]
    state[key] = state[key].clone().fill_(float("nan"))
    save_file(state, b / "model.safetensors")
    _rehash(b)
    with pytest.raises(BundleError, match=rf"model\.safetensors: non-finite .*{key}"):
        Bundle.from_pretrained(b)
    good = Bundle.from_pretrained(run[1] / "final")
    with torch.no_grad():
        good.model.state_dict()[key].fill_(float("inf"))
    with pytest.raises(BundleError, match=rf"not written: non-finite .*{key}"):
        good.save_pretrained(tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_version_2_bundles_load_unverified(run, tmp_path):
    b = _copy(run[1] / "last", tmp_path / "b")
    _edit(b, lambda d: (d.update(format_version=2), d.pop("sha256")))
    ok = Bundle.from_pretrained(b)
    assert load_optimizer_state(b) is not None
    assert ok.to_dict()["format_version"] == 3  # what it would be written as


def test_a_bundle_from_before_per_source_preprocessing_reads_as_built(run, tmp_path):
    """A config.json written before ``preprocess.by_profile`` and ``relation_settings.omit``
    existed was preprocessed alike for every source and omitted no relation: it loads so, not
    with today's defaults."""
    b = _copy(run[1] / "last", tmp_path / "b")
    assert Bundle.from_pretrained(b).graph_config.preprocess.by_profile  # today's default
    _edit(b, _drop("graph_config", "preprocess", "by_profile"))
    _edit(b, _drop("graph_config", "relation_settings", "omit"))
    old = Bundle.from_pretrained(b).graph_config
    assert old.preprocess.by_profile == {} and old.relation_settings.omit == {}
    _edit(b, _set("graph_config", "preprocess", "by_profile", {"zed": {"enable": ["blur"]}}))
    with pytest.raises(BundleError, match=r"config\.json: invalid"):
        Bundle.from_pretrained(b)


def test_round_trip_records_checksums(run, tmp_path):
    a = Bundle.from_pretrained(run[1] / "last")
    d = orjson.loads((run[1] / "last" / "config.json").read_bytes())
    assert set(d["sha256"]) == {"model.safetensors", "optimizer.safetensors"}
    assert d["sha256"]["model.safetensors"] == sha256_file(run[1] / "last" / "model.safetensors")
    path = a.save_pretrained(tmp_path / "b")
    assert set(orjson.loads((path / "config.json").read_bytes())["sha256"]) == {
        "model.safetensors"
    }


def test_training_stops_at_the_first_non_finite_loss(run, tmp_path):
    st = read_store(run[0])
    tr, te = loso_takes(st, st.meta.split["subjects"][0])
    cfg = TrainConfig(epochs=2, batch_size=16, max_steps_per_epoch=3)
    with pytest.raises(TrainingDivergedError, match=r"loss is nan at epoch 0 step 0"):
        train_run(st, tr, te, "mpnn", tmp_path / "r", replace(cfg, beta_mse=float("nan")),
                  None, TINY)  # fmt: skip
    assert not (tmp_path / "r" / "last").exists() and not (tmp_path / "r" / "final").exists()
    with pytest.raises(TrainingDivergedError, match=r"at epoch 0 step [12]"):  # inf weights
        train_run(st, tr, te, "mpnn", tmp_path / "s", replace(cfg, lr=1e30, schedule="constant"),
                  None, TINY)  # fmt: skip
    assert not (tmp_path / "s" / "last").exists()
