"""The synthetic release generator: format, determinism and the simulated content."""

from __future__ import annotations

import csv
import io
import itertools
import json
import re
import zipfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from bimacs_pipeline.relations import (
    BOX_AXES,
    RelationConfig,
    compute_relations,
    triples_to_masks,
)
from bimacs_pipeline.synth import SynthConfig, generate, iter_takes
from bimacs_pipeline.synth.writer import WRITTEN_MASK, WRITTEN_RELATIONS
from bimacs_pipeline.vocab import ACTION_ID, ACTIONS, OBJECT_ID, RELATION_ID, canonical_object

KIT_CLASSES = {
    "bowl",
    "knife",
    "screwdriver",
    "cuttingboard",
    "whisk",
    "hammer",
    "bottle",
    "cup",
    "banana",
    "cereals",
    "sponge",
    "woodenwedge",
    "saw",
    "harddrive",
    "LeftHand",
    "RightHand",
    "box",
}
#: Detector-style indices the format notes confirm (not the documented object ids).
DETECTOR_INDEX = {
    "LeftHand": 0,
    "RightHand": 0,
    "bowl": 1,
    "whisk": 5,
    "bottle": 7,
    "cup": 9,
    "banana": 10,
    "cereals": 11,
}
OBJECT_KEYS = {
    "bounding_box",
    "certainty",
    "class_index",
    "class_name",
    "colour",
    "instance_name",
    "past_bounding_box",
}
COOKING = "task_1_k_cooking"
CLEAR_UP = "task_10_s_clear_up"
COOKING_ORDER = {
    "right_hand": ["idle", "approach", "lift", "stir", "place", "retreat", "idle"],
    "left_hand": [
        "idle",
        "approach",
        "hold",
        "approach",
        "lift",
        "pour",
        "place",
        "retreat",
        "idle",
    ],
}
SMALL = SynthConfig(
    subjects=2, takes=3, seed=3, fps_15_fraction=0.3, dropout_rate=0.02, nan_rate=0.005
)
_FRAME = re.compile(
    r"/(subject_\d+/[^/]+/take_\d+)/(3d_objects|spatial_relations)/frame_(\d+)\.json$"
)
_GT = re.compile(r"/(subject_\d+/[^/]+/take_\d+)\.json$")
_META = re.compile(r"/(subject_\d+/[^/]+/take_\d+)/rgb/metadata\.csv$")


def _members(path: Path) -> dict[str, bytes]:
    """All members of a written zip or folder, name -> bytes."""
    if path.is_dir():
        return {
            p.relative_to(path).as_posix(): p.read_bytes()
            for p in sorted(path.rglob("*"))
            if p.is_file()
        }
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in z.namelist()}


class Release:
    """A generated release, parsed independently of the package's readers."""

    def __init__(self, paths: list[Path]) -> None:
        self.paths = {p.name.removesuffix(".zip"): p for p in paths}
        self.frames: dict[str, dict[str, dict[int, list]]] = defaultdict(
            lambda: {"3d_objects": {}, "spatial_relations": {}}
        )
        self.raw_frames: dict[str, dict[int, str]] = defaultdict(dict)
        for kind in ("bimacs_derived_data_3d_objects", "bimacs_derived_data_spatial_relations"):
            for name, data in _members(self.paths[kind]).items():
                m = _FRAME.search("/" + name)
                assert m is not None, name
                self.frames[m[1]][m[2]][int(m[3])] = json.loads(data)
                if m[2] == "3d_objects":
                    self.raw_frames[m[1]][int(m[3])] = data.decode()
        self.gt = self._by_take("bimacs_rgbd_data_ground_truth", _GT, json.loads)
        self.gt_objects = self._by_take("bimacs_rgbd_data_ground_truth_objects", _GT, json.loads)
        self.meta = self._by_take(
            "bimacs_rgbd_data_metadata",
            _META,
            lambda b: {r["name"]: int(r["value"]) for r in csv.DictReader(io.StringIO(b.decode()))},
        )

    def _by_take(self, kind: str, pattern: re.Pattern, load) -> dict:
        out = {}
        for name, data in _members(self.paths[kind]).items():
            m = pattern.search("/" + name)
            assert m is not None, name
            out[m[1]] = load(data)
        return out

    def n_frames(self, take: str) -> int:
        return len(self.frames[take]["3d_objects"])

    def tracks(self, take: str) -> dict[str, np.ndarray]:
        """instance name -> (T, 6) boxes, NaN where not listed."""
        objs = self.frames[take]["3d_objects"]
        T = self.n_frames(take)
        out: dict[str, np.ndarray] = {}
        for t in range(T):
            for o in objs[t]:
                arr = out.setdefault(o["instance_name"], np.full((T, 6), np.nan))
                arr[t] = [o["bounding_box"][k] for k in BOX_AXES]
        return out


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Release:
    return Release(generate(tmp_path_factory.mktemp("synth"), SMALL))


def test_deterministic_bytes(tmp_path: Path) -> None:
    cfg = SynthConfig(subjects=1, takes=2, seed=11)
    a, b = generate(tmp_path / "a", cfg), generate(tmp_path / "b", cfg)
    assert [p.name for p in a] == [p.name for p in b]
    for pa, pb in zip(a, b, strict=True):
        assert pa.read_bytes() == pb.read_bytes(), pa.name
    c = generate(tmp_path / "c", SynthConfig(subjects=1, takes=2, seed=12))
    assert a[0].read_bytes() != c[0].read_bytes()


def test_dir_format_matches_zip(tmp_path: Path) -> None:
    cfg = SynthConfig(subjects=1, takes=1, tasks=(CLEAR_UP,))
    zips = generate(tmp_path / "z", cfg)
    dirs = generate(
        tmp_path / "d", SynthConfig(subjects=1, takes=1, tasks=(CLEAR_UP,), format="dir")
    )
    assert [p.name for p in dirs] == [p.name.removesuffix(".zip") for p in zips]
    for pz, pd in zip(zips, dirs, strict=True):
        if pz.suffix == ".zip":
            assert _members(pz) == _members(pd)
        else:
            assert pz.read_bytes() == pd.read_bytes()


def test_layout(release: Release) -> None:
    assert set(release.paths) == {
        "bimacs_derived_data_3d_objects",
        "bimacs_derived_data_spatial_relations",
        "bimacs_rgbd_data_ground_truth",
        "bimacs_rgbd_data_ground_truth_objects",
        "bimacs_rgbd_data_metadata",
        "bimacs_rgbd_data_cam_norm.json",
    }
    expected = {f"subject_{s}/{t}/take_{k}" for s in (1, 2) for t in SMALL.tasks for k in range(3)}
    assert set(release.frames) == expected
    assert set(release.gt) == set(release.gt_objects) == set(release.meta) == expected
    names = _members(release.paths["bimacs_derived_data_3d_objects"])
    assert all(n.startswith("bimacs_derived_data/") for n in names)
    assert not any(re.search(r"frame_0\d+\.json$", n) for n in names)  # no zero padding
    for take, kinds in release.frames.items():
        T = release.meta[take]["frameCount"]
        assert sorted(kinds["3d_objects"]) == list(range(T))
        assert sorted(kinds["spatial_relations"]) == list(range(T))
        assert release.meta[take]["fps"] in (15, 30)
    cam = json.loads(release.paths["bimacs_rgbd_data_cam_norm.json"].read_bytes())
    assert cam["key_indices"] == [0, 6]
    assert set(cam["map"]["0"]) == {"angle", "offset_rl", "offset_h", "offset_d"}


def test_object_fields(release: Release) -> None:
    finite = []
    for take, kinds in release.frames.items():
        for t, objs in kinds["3d_objects"].items():
            assert json.dumps(objs, indent=2, sort_keys=True) == release.raw_frames[take][t]
            for o in objs:
                assert set(o) == OBJECT_KEYS
                assert set(o["bounding_box"]) == set(BOX_AXES) == set(o["past_bounding_box"])
                assert o["class_name"] in KIT_CLASSES
                name = canonical_object(o["class_name"])
                assert name is not None
                if o["class_name"] in DETECTOR_INDEX:
                    assert o["class_index"] == DETECTOR_INDEX[o["class_name"]]
                assert re.fullmatch(re.escape(o["class_name"]) + r"_\d+", o["instance_name"])
                assert 0.8 < o["certainty"] <= 1.0
                assert len(o["colour"]) == 3
                finite.append([o["bounding_box"][k] for k in BOX_AXES])
    b = np.array(finite)
    b = b[np.isfinite(b).all(axis=1)]
    assert (b[:, 0::2] <= b[:, 1::2]).all()
    # millimetres, KIT camera axes: table at y ~ -800, objects 0.9-1.5 m away (z negative)
    assert b[:, 2].min() > -810 and np.percentile(b[:, 2], 50) < -650
    assert b[:, 4].min() > -1600 and b[:, 5].max() < -880
    assert np.abs(b[:, :2]).max() < 700
    # class_index is the detector's, not the documented object id
    assert DETECTOR_INDEX["bowl"] != OBJECT_ID["bowl"]


def test_relations_match_engine(release: Release) -> None:
    allowed = {RELATION_ID[r] for r in WRITTEN_RELATIONS}
    for take, kinds in release.frames.items():
        objs, rels = kinds["3d_objects"], kinds["spatial_relations"]
        T = len(objs)
        N = max(len(v) for v in objs.values())
        boxes, past = np.full((T, N, 6), np.nan), np.full((T, N, 6), np.nan)
        valid = np.zeros((T, N), dtype=bool)
        for t in range(T):
            for i, o in enumerate(objs[t]):
                boxes[t, i] = [o["bounding_box"][k] for k in BOX_AXES]
                past[t, i] = [o["past_bounding_box"][k] for k in BOX_AXES]
                valid[t, i] = True
        rows = [
            (t, r["subject_index"], r["object_index"], RELATION_ID[r["relation_name"]])
            for t in range(T)
            for r in rels[t]
        ]
        trip = np.array(rows, dtype=np.int64).reshape(-1, 4)
        assert set(trip[:, 3].tolist()) <= allowed
        counts = valid.sum(axis=1)
        assert (trip[:, 1] < counts[trip[:, 0]]).all() and (trip[:, 2] < counts[trip[:, 0]]).all()
        assert (trip[:, 1] != trip[:, 2]).all()
        written = triples_to_masks(*trip.T, shape=(T, N))
        expect = compute_relations(boxes, past, valid, RelationConfig(zeta=5.0)) & WRITTEN_MASK
        np.testing.assert_array_equal(written, expect, err_msg=take)


def _segments(seq: list) -> tuple[list[int], list, int]:
    return seq[0:-1:2], seq[1::2], seq[-1]


def test_ground_truth_format(release: Release) -> None:
    conventions, nulls = set(), 0
    for take, gt in release.gt.items():
        T = release.n_frames(take)
        assert list(gt) == ["right_hand", "left_hand"]
        for seq in gt.values():
            assert len(seq) % 2 == 1
            keys, labels, end = _segments(seq)
            assert keys[0] == 0 and all(a < b for a, b in itertools.pairwise(keys))
            assert keys[-1] < end
            assert all(a is None or 0 <= a < len(ACTIONS) for a in labels)
            nulls += sum(a is None for a in labels)
            assert end in (T, T - 1)
            conventions.add(end == T)
    assert conventions == {True, False}  # both end-frame conventions occur
    assert nulls > 0  # an occasional unlabelled segment


def test_object_ground_truth_agrees(release: Release) -> None:
    for take, gt in release.gt_objects.items():
        names = {
            o["instance_name"]: o["class_name"]
            for objs in release.frames[take]["3d_objects"].values()
            for o in objs
        }
        for hand, seq in gt.items():
            keys, labels, end = _segments(seq)
            ikeys, ilabels, iend = _segments(release.gt[take][hand])
            assert (keys, end) == (ikeys, iend)
            for (action, obj, inst), a in zip(labels, ilabels, strict=True):
                assert a == action or (a is None and action == 0)
                if action == ACTION_ID["idle"]:
                    assert obj is None and inst is None
                else:
                    assert OBJECT_ID[canonical_object(names[inst])] == obj


def _actions(seq: list) -> list[str]:
    """Action names of an object-labelled sequence."""
    return [ACTIONS[label[0]] for label in seq[1::2]]


def test_cooking_fixed_clear_up_varies(release: Release) -> None:
    orders = set()
    for take, gt in release.gt_objects.items():
        if COOKING in take:
            for hand, seq in gt.items():
                assert _actions(seq) == COOKING_ORDER[hand], (take, hand)
        else:
            picks = sorted(
                (k, lab[2])
                for seq in gt.values()
                for k, lab in zip(seq[0:-1:2], seq[1::2], strict=True)
                if lab[0] == ACTION_ID["approach"]
            )
            assert len(picks) >= 2
            orders.add(tuple(inst.rsplit("_", 1)[0] for _, inst in picks))
            for seq in gt.values():
                acts = [a for a in _actions(seq) if a != "idle"]
                assert acts == ["approach", "lift", "place", "retreat"] * (len(acts) // 4)
    assert len(orders) >= 3  # sets and orders of objects differ between takes


def test_fps_15_takes(tmp_path: Path) -> None:
    cfg = SynthConfig(
        subjects=1, takes=1, tasks=(COOKING,), fps_15_fraction=1.0, dropout_rate=0, nan_rate=0
    )
    rel = Release(generate(tmp_path, cfg))
    take = f"subject_1/{COOKING}/take_0"
    assert rel.meta[take]["fps"] == 15 and rel.meta[take]["frameCount"] == rel.n_frames(take)
    objs = rel.frames[take]["3d_objects"]
    for t in (0, 3, 40):
        by_name = {o["instance_name"]: o for o in objs[max(t - 5, 0)]}
        for o in objs[t]:
            assert o["past_bounding_box"] == by_name[o["instance_name"]]["bounding_box"]
    rel30 = Release(generate(tmp_path / "b", SynthConfig(subjects=1, takes=2, fps_15_fraction=0.0)))
    assert all(m["fps"] == 30 for m in rel30.meta.values())


def test_dropouts_and_nan(release: Release, tmp_path: Path) -> None:
    short = nan = 0
    for take, kinds in release.frames.items():
        n_inst = len(release.tracks(take))
        for objs in kinds["3d_objects"].values():
            short += len(objs) < n_inst
            nan += sum(any(v != v for v in o["bounding_box"].values()) for o in objs)
    assert short > 0 and nan > 0
    clean = Release(
        generate(
            tmp_path,
            SynthConfig(subjects=1, takes=1, tasks=(CLEAR_UP,), dropout_rate=0.0, nan_rate=0.0),
        )
    )
    for take, kinds in clean.frames.items():
        n_inst = len(clean.tracks(take))
        assert all(len(objs) == n_inst for objs in kinds["3d_objects"].values())


def test_grasped_object_moves_with_hand(release: Release) -> None:
    checked = 0
    for take, gt in release.gt_objects.items():
        tracks = release.tracks(take)
        hands = {
            h: next(n for n in tracks if n.startswith(k))
            for h, k in (("right_hand", "RightHand_"), ("left_hand", "LeftHand_"))
        }
        for hand, seq in gt.items():
            for k0, lab, k1 in zip(seq[0:-1:2], seq[1::2], seq[2::2], strict=True):
                if lab[0] not in (ACTION_ID["lift"], ACTION_ID["place"]):
                    continue
                ob, hb = tracks[lab[2]][k0:k1], tracks[hands[hand]][k0:k1]
                ok = np.isfinite(ob).all(axis=1) & np.isfinite(hb).all(axis=1)
                oc = (ob[ok, 0::2] + ob[ok, 1::2]) / 2
                hc = (hb[ok, 0::2] + hb[ok, 1::2]) / 2
                d = (oc - hc)[:, [0, 2]]  # horizontal offset hand -> object
                assert np.abs(d - d.mean(axis=0)).max() < 20.0, (take, hand, lab)
                # both boxes touch in every frame
                lo = np.maximum(ob[ok, 0::2], hb[ok, 0::2])
                hi = np.minimum(ob[ok, 1::2], hb[ok, 1::2])
                assert (lo <= hi + 10.0).all()
                if lab[0] == ACTION_ID["place"]:
                    assert np.linalg.norm(oc[-1] - oc[0]) > 50.0  # the object travelled
                checked += 1
    assert checked > 20


def test_iter_takes_matches_written_lengths(release: Release) -> None:
    takes = {t.key: t for t in iter_takes(SMALL)}
    assert set(takes) == set(release.frames)
    for key, t in takes.items():
        assert t.plan.n_frames == release.n_frames(key)
        assert t.plan.fps == release.meta[key]["fps"]


def test_rejects_unknown_task(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot script"):
        generate(tmp_path, SynthConfig(tasks=("task_4_k_wiping",)))


def test_take_independent_of_config_size() -> None:
    small = next(iter_takes(SynthConfig(subjects=1, takes=1, tasks=(CLEAR_UP,))))
    big = next(t for t in iter_takes(SynthConfig(subjects=2, takes=3)) if t.key == small.key)
    np.testing.assert_array_equal(small.observation.boxes, big.observation.boxes)
    np.testing.assert_array_equal(small.masks, big.masks)
