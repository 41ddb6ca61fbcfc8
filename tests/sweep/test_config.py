"""The sweep config: TOML and YAML read alike, every error names the file and the line."""

from __future__ import annotations

import pytest

from taskgraph_models.sweep.config import SweepConfigError, load_config, resolved

GOOD_TOML = """\
out = "runs/x"
models = ["mpnn", "decoder_only"]
seeds = 2

[train]
epochs = 3

[[experiment]]
name = "cooking"
shards = "sh"
tasks = ["cooking"]

[[experiment]]
name = "all"
shards = "sh"
seeds = [5]

[experiment.train]
lr = 0.01
"""

GOOD_YAML = """\
out: runs/x
models: [mpnn, decoder_only]
seeds: 2
train:
  epochs: 3
experiment:
  - name: cooking
    shards: sh
    tasks: [cooking]
  - name: all
    shards: sh
    seeds: [5]
    train:
      lr: 0.01
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_toml_and_yaml_give_the_same_config_and_defaults_merge(tmp_path):
    a = load_config(_write(tmp_path, "s.toml", GOOD_TOML))
    b = load_config(_write(tmp_path, "s.yaml", GOOD_YAML))
    assert a == b
    r0, r1 = resolved(a, a.experiment[0]), resolved(a, a.experiment[1])
    assert r0.seeds == [0, 1] and r1.seeds == [5]
    assert r0.train == {"epochs": 3} and r1.train == {"epochs": 3, "lr": 0.01}
    assert r0.models == ["mpnn", "decoder_only"] and a.experiment[1].tasks is None


@pytest.mark.parametrize(
    ("old", "new", "line", "words"),
    [
        ("lr = 0.01", "lr = 0.01\nepoch = 2", 20, ["experiment[1].train.epoch", "unknown"]),
        ("lr = 0.01", 'lr = "fast"', 19, ["experiment[1].train.lr: Input should be a valid num"]),
        ('models = ["mpnn", "decoder_only"]', 'models = ["mpnn", "gnn"]', 2, ["models", "gnn"]),
        ('tasks = ["cooking"]', 'tasks = ["cooking"]\nheld_out = 3', 12,
         ["experiment[0].held_out", "Extra inputs"]),
        ('name = "all"', 'name = "a/b"', 14, ["experiment[1].name", "pattern"]),
        ("seeds = 2", "seeds = 0", 3, ["seeds", "between 1 and 1000"]),
        ('tasks = ["cooking"]', 'tasks = ["cookin"]', 11, ["experiment[0].tasks", "'cookin'"]),
        ("[train]\nepochs = 3", "[train]\nepochs = 3\nseed = 4", 7, ["train.seed", "itself"]),
        ("[train]\nepochs = 3", "[train]\nepochs = -3", 6,
         ["train.epochs", "greater than or equal to 1"]),
        ("[train]\nepochs = 3", "[train]\nepochs = 3\nbatch_size = 0", 7, ["train.batch_size"]),
        ("[train]\nepochs = 3", "[train]\nepochs = 3\nwarmup = -5", 7, ["train.warmup"]),
    ],
)
def test_toml_errors_name_file_line_and_key(tmp_path, old, new, line, words):
    assert old in GOOD_TOML
    p = _write(tmp_path, "s.toml", GOOD_TOML.replace(old, new, 1))
    with pytest.raises(SweepConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{line}:"), msg
    for w in words:
        assert w in msg, msg


def test_yaml_errors_name_the_line(tmp_path):
    p = _write(tmp_path, "s.yaml", GOOD_YAML.replace("      lr: 0.01", "      lr: fast"))
    with pytest.raises(SweepConfigError, match=rf"^{p}:14: experiment\[1\]\.train\.lr"):
        load_config(p)
    p = _write(tmp_path, "t.yaml", GOOD_YAML.replace("seeds: [5]", "seeds: [5"))
    with pytest.raises(SweepConfigError, match=rf"^{p}:\d+: not valid YAML"):
        load_config(p)


def test_syntax_model_fields_and_missing_keys(tmp_path):
    p = _write(tmp_path, "s.toml", GOOD_TOML.replace("epochs = 3", "epochs = "))
    with pytest.raises(SweepConfigError, match=rf"^{p}: not valid TOML: .*line 6"):
        load_config(p)
    p = _write(tmp_path, "s.toml", GOOD_TOML + "\n[model]\nwidth = 3\n")
    with pytest.raises(SweepConfigError, match=r"unknown config fields \['width'\]"):
        load_config(p)
    p = _write(tmp_path, "s.toml", GOOD_TOML.replace('shards = "sh"\nseeds', "seeds"))
    with pytest.raises(SweepConfigError, match=rf"^{p}:13: experiment\[1\]\.shards: Field req"):
        load_config(p)
    p = _write(tmp_path, "s.toml", GOOD_TOML.replace('name = "all"', 'name = "cooking"'))
    with pytest.raises(SweepConfigError, match="experiment names repeat"):
        load_config(p)
    with pytest.raises(SweepConfigError, match=r"\.toml, \.yaml or \.yml"):
        load_config(_write(tmp_path, "s.json", "{}"))


def test_the_shipped_configs_validate():
    from pathlib import Path

    configs = sorted((Path(__file__).resolve().parents[2] / "configs").glob("*.toml"))
    assert len(configs) >= 5
    for c in configs:
        cfg = load_config(c)
        assert cfg.experiment and cfg.out


def test_a_yaml_alias_bomb_is_refused_before_it_expands(tmp_path):
    """Nine levels of nine aliases each would be 9^9 values: refused at the first alias,
    naming its line, with nothing built."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    p = _write(tmp_path, "bomb.yaml", "\n".join(lines) + "\n")
    with pytest.raises(SweepConfigError, match=rf"{p}:2: a YAML alias"):
        load_config(p)


@pytest.mark.parametrize("seeds", ["1000000000", "[" + ", ".join(map(str, range(1001))) + "]"])
def test_a_seed_count_or_list_beyond_1000_is_refused(tmp_path, seeds):
    p = _write(tmp_path, "s.toml", GOOD_TOML.replace("seeds = 2", f"seeds = {seeds}"))
    with pytest.raises(SweepConfigError, match=r"s\.toml:3: seeds.*1000"):
        load_config(p)

