"""The online graph builder reproduces the offline windows frame by frame."""

from __future__ import annotations

import numpy as np
import pytest

from bimacs_pipeline.graphs import GraphConfig, WindowSpec, build_graphs, read_store
from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from bimacs_pipeline.ingest.takearrays import load_take
from bimacs_pipeline.preprocess import PreprocessConfig
from bimacs_pipeline.synth import SynthConfig, generate
from taskgraph_models.batch import INPUTS, TARGETS, check
from taskgraph_models.data import GraphWindows
from taskgraph_models.planning.online import ActionHistory, OnlineGraphBuilder

#: online, every prediction step lies ahead (the take's end is unknown): all but horizon_mask
MODEL_KEYS = tuple(k for k in INPUTS if k != "horizon_mask")


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    root = tmp_path_factory.mktemp("online")
    generate(
        root / "rel",
        SynthConfig(
            subjects=1,
            takes=1,
            tasks=("task_10_s_clear_up",),
            fps_15_fraction=0.0,
            seed=11,
            nan_rate=0.005,
        ),
    )
    ingest([root / "rel"], root / "ds", jobs=1)
    cfg = GraphConfig(WindowSpec(H=5, S=4, P=3, n_past=6), mirror=False, relations="recompute",
                      preprocess=PreprocessConfig(enabled=frozenset()))  # fmt: skip
    build_graphs(root / "ds", root / "sh", cfg)
    return root, cfg


def test_online_batches_equal_offline_windows(offline):
    root, cfg = offline
    st = read_store(root / "sh")
    norm = st.meta.normalisation["all"]
    ds = GraphWindows(st, np.array([0]), norm, labelled_only=False)
    m = read_manifest(root / "ds")
    take = load_take(m, m.takes[0])
    rc = cfg.relation_settings.engine_config("kit", take.fps)
    b = OnlineGraphBuilder(take.object_ids, st.meta.takes[0]["task_id"], ds.spec, ds.standardiser,
                           rc, n_objects=ds.n_objects, n_nodes=st.pos.shape[1])  # fmt: skip
    hist = ActionHistory()
    checked = 0
    for t in range(take.n_frames):
        b.push(take.boxes[t], take.valid[t])
        for h in range(2):
            hist.start(
                h, int(take.action[t, h]), int(take.object_[t, h]), t, int(take.target[t, h])
            )
        if t in (0, 3, 17, 40, take.n_frames // 2, take.n_frames - 1):
            online, ref = b.batch(hist), ds.batch(np.array([t]))
            assert check(online) == [] and check(ref, INPUTS | TARGETS) == []
            for key in MODEL_KEYS:
                np.testing.assert_allclose(
                    online[key].numpy(), ref[key].numpy(), atol=1e-6, err_msg=f"frame {t}: {key}"
                )
            checked += 1
    assert checked == 6


def test_the_batch_declaration_catches_departures():
    from tests._batches import random_batch

    b = random_batch(B=3, N=5, H=4, P=2, n_past=3)
    assert check(b) == []
    bad = b | {"edges": b["edges"].long(), "hist_mask": b["hist_mask"][:, :3]}
    problems = check(bad)
    assert any(p.startswith("edges: dtype") for p in problems)
    assert any(p.startswith("hist_mask: H = 3") for p in problems)
    assert check({k: v for k, v in b.items() if k != "t"}) == ["t: missing"]
