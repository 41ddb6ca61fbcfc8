"""The msgspec fast paths against the ways they replace, on hostile input too.

* frame files decoded by msgspec into typed structs (``parse._objects_streamed``,
  ``parse._relations_streamed``) against the orjson whole-take path that names bad files: where
  the fast path returns, it returns the same columns; where it does not, the whole-take path
  decides, with the same error as before;
* the zip central directory read with numpy against the loop per record, and members inflated
  by libdeflate against zlib;
* a take fingerprinted by its worker against the parent's fingerprint.
"""

from __future__ import annotations

import gc
import hashlib
import json
import math
import zipfile
import zlib
from pathlib import Path

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from bimacs_pipeline.errors import IngestError
from bimacs_pipeline.ingest import parse, zipformat
from bimacs_pipeline.ingest.layout import discover
from bimacs_pipeline.ingest.run import _fingerprint, ingest, resolve_sources
from bimacs_pipeline.ingest.sources import ZipSource
from bimacs_pipeline.ingest.take import TakeOptions
from bimacs_pipeline.input_rules import box_rule
from bimacs_pipeline.vocab import RELATION_ID
from tests._mini import obj, write_take
from tests.conftest import REAL

FUZZ = settings(
    max_examples=120,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _where(t: int) -> str:
    return f"frame_{t}.json"


def _equal_columns(a: tuple, b: tuple) -> None:
    (cols_a, counts_a), (cols_b, counts_b) = a, b
    assert np.array_equal(counts_a, counts_b)
    assert cols_a[0] == cols_b[0] and cols_a[1] == cols_b[1]
    for x, y in zip(cols_a[2:], cols_b[2:]):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(x, y, equal_nan=True)
        assert np.array_equal(np.signbit(x), np.signbit(y))  # -0.0 stays -0.0


def _objects_agree(blobs: list[bytes]) -> str:
    """The fast path returns what the whole-take path returns, or hands over to it; which."""
    try:
        fast = parse._objects_streamed(blobs)
    except parse._IrregularError:
        fast = None
    try:
        whole = parse._objects_whole(blobs, _where, box_rule(1e-3))
    except IngestError:
        assert fast is None, "the fast path read a file the whole-take path refuses"
        return "error"
    if fast is None:
        return "handed over"
    _equal_columns(fast, whole)
    return "fast"


NUMBER = (
    st.floats(allow_nan=False, allow_infinity=False, width=64)
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.sampled_from([0, -0.0, 0.0, 1e-320, 2**53 + 1, 2**63, 2**64 - 1, 2**64])
)
ODD = st.sampled_from([True, False, None, "1.5", [], {}, 1.0, 2**63, -(2**63) - 1, "x" * 300])
VALUE = NUMBER | ODD


@st.composite
def _entries(draw: st.DrawFn) -> dict:
    e = obj("bowl_1", "bowl", 0.0)
    for key in ("bounding_box", "past_bounding_box"):
        if draw(st.integers(0, 9)) == 0:  # numbers of any kind (an order broken, too)
            e[key] = {k: draw(NUMBER) if draw(st.booleans()) else v for k, v in e[key].items()}
        elif draw(st.booleans()):  # in order, as integers or floats
            lo, hi = sorted([draw(NUMBER), draw(NUMBER)])
            e[key] = {k: lo if k.endswith("0") else hi for k in e[key]}
    if draw(st.integers(0, 9)) == 0:  # a field broken, dropped, or an extra one
        key = draw(st.sampled_from([*e, "bounding_box.x0", "colour.1", "extra"]))
        how = draw(st.sampled_from(["value", "drop"]))
        top, _, sub = key.partition(".")
        if top == "extra":
            e["extra"] = draw(VALUE)
        elif sub:
            parent = e[top]
            if how == "drop" and isinstance(parent, dict):
                del parent[sub]
            else:
                parent[int(sub) if isinstance(parent, list) else sub] = draw(VALUE)
        elif how == "drop":
            del e[top]
        else:
            e[top] = draw(VALUE)
    if draw(st.integers(0, 3)) == 0:
        e["instance_name"] = draw(st.sampled_from(["bowl_2", "cup_1", "bówl_1", "", "a" * 70]))
    return e


def _dumps(doc: object, style: int) -> bytes:
    if style == 0:
        return json.dumps(doc, separators=(",", ":")).encode()
    return json.dumps(doc, indent=2 if style == 1 else None).encode()  # NaN literals too


@FUZZ
@given(
    frames=st.lists(st.lists(_entries(), max_size=4), min_size=1, max_size=20),
    style=st.sampled_from([0, 1, 2]),
)
@example(frames=[[obj("bowl_1", "bowl", -0.0)]], style=1)
@example(frames=[[{**obj("bowl_1", "bowl", 0.0), "certainty": True}]], style=0)
@example(frames=[[{**obj("bowl_1", "bowl", 0.0), "class_index": 1.0}]], style=0)
@example(frames=[[{**obj("bowl_1", "bowl", 0.0), "colour": [1, 2, 3, 4]}]], style=0)
@example(frames=[[{**obj("bowl_1", "bowl", 0.0), "past_bounding_box": None}]], style=0)
@example(frames=[[obj("bowl_1", "bowl", math.nan)], [obj("bowl_1", "bowl", 1.0)]], style=1)
def test_objects_fast_path_equals_the_whole_take_path(frames: list, style: int) -> None:
    _objects_agree([_dumps(f, style) for f in frames])


@pytest.mark.parametrize(
    "data",
    [
        b'[{"bounding_box": {"x0": 1',  # truncated
        b"",
        b"\xef\xbb\xbf[]",
        b'[{"instance_name": "\\ud800"}]',
        b"{}",
        b"[1, 2]",
        b"[" + b",".join([orjson.dumps(obj("bowl_1", "bowl", 0.0))] * 2) + b"] x",
    ],
)
def test_a_file_msgspec_refuses_gets_the_error_of_before(data: bytes) -> None:
    good = orjson.dumps([obj("bowl_1", "bowl", 0.0)])
    assert _objects_agree([good, data]) in ("error", "handed over")


def test_duplicate_keys_and_extra_fields_read_as_orjson_reads_them() -> None:
    e = orjson.dumps(obj("bowl_1", "bowl", 0.0))[:-1]
    blob = b"[" + e + b', "certainty": 0.25, "x": [1, {"y": null}], "class_index": 7}]'
    assert _objects_agree([blob]) == "fast"
    (cols, _) = parse._objects_streamed([blob])
    assert cols[3][0] == 0.25 and cols[2][0] == 7  # the last of a duplicated key, as orjson


REL_NAMES = st.sampled_from([*RELATION_ID, "levitating", "Left of"])
REL_INDEX = st.integers(0, 3) | st.sampled_from([-1, 2**63, True, 1.0, None, "0"])


@st.composite
def _relation(draw: st.DrawFn) -> dict:
    r = {
        "subject_index": draw(st.integers(0, 3)),
        "relation_name": draw(st.sampled_from(list(RELATION_ID))),
        "object_index": draw(st.integers(0, 3)),
    }
    if draw(st.integers(0, 4)) == 0:
        key = draw(st.sampled_from(list(r)))
        r[key] = draw(REL_NAMES if key == "relation_name" else REL_INDEX)
    if draw(st.integers(0, 9)) == 0:
        del r[draw(st.sampled_from(list(r)))]
    return r


@FUZZ
@given(files=st.lists(st.lists(_relation(), max_size=6), min_size=1, max_size=40))
def test_relations_fast_path_equals_the_whole_take_path(files: list) -> None:
    blobs = {t: orjson.dumps(f) for t, f in enumerate(files)}
    frames = sorted(blobs)
    try:
        fast = parse._relations_streamed(blobs, frames, RELATION_ID)
    except parse._IrregularError:
        fast = None
    try:
        whole = parse._relations_whole(blobs, frames, RELATION_ID, _where)
    except (IngestError, KeyError, TypeError, ValueError, OverflowError):
        assert fast is None
        return
    if fast is not None:
        for x, y in zip(fast, whole):
            assert x.dtype == y.dtype and np.array_equal(x, y)


def test_the_relation_decoder_hands_back_the_literal_strings() -> None:
    dec = parse._relation_decoder(tuple(RELATION_ID))
    (r,) = dec.decode(b'[{"subject_index": 0, "relation_name": "left of", "object_index": 1}]')
    assert r.relation_name is next(n for n in RELATION_ID if n == "left of")


@pytest.mark.skipif(not REAL.is_dir(), reason="real recordings not found")
@pytest.mark.parametrize("name", ["ours_zed_cooking.tar.xz", "optitrack_cooking.tar.xz"])
def test_real_recordings_take_the_fast_path(name: str) -> None:
    srcs, profiles = resolve_sources([REAL / name])
    layout = discover([s.names() for s in srcs], profiles, [p.name for p in profiles])
    for tf in list(layout.takes.values())[:3]:
        blobs = [srcs[0].read(tf.objects[t][1]) for t in range(len(tf.objects))]
        fast = parse._objects_streamed(blobs)  # no hand-over on real files
        _equal_columns(fast, parse._objects_whole(blobs, _where, box_rule(tf.profile.scale_to_m)))
        rel = {t: srcs[0].read(m[1]) for t, m in tf.relations.items() if t < len(blobs)}
        a = parse._relations_streamed(rel, sorted(rel), RELATION_ID)
        b = parse._relations_whole(rel, sorted(rel), RELATION_ID, _where)
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


# --- the zip central directory with numpy --------------------------------------------------


def _directory(path: Path) -> bytes:
    with open(path, "rb") as f:
        end = zipfile._EndRecData(f)
        f.seek(end[zipfile._ECD_OFFSET])
        return f.read(end[zipfile._ECD_SIZE])


@pytest.mark.filterwarnings("ignore:Duplicate name:UserWarning")
@pytest.mark.parametrize(
    "names, comment, vectorised",
    [
        (["r/a.json", "r/b.json", "r/twice.json", "r/twice.json", "x.csv"], b"", True),
        (["r/a.json", "r/b.json"], b"a comment", True),
        (["r/a.json", "r/b.json"], b"PK\x01\x02", False),  # a signature in a comment: the loop
        (["r/ünïcode.json", "r/a.json"], b"", False),  # not ASCII: the loop
        (["r/PK\x01\x02.json", "r/a.json"], b"", False),  # a signature inside a name: the loop
        (["r/a~NUL~b.json"], b"", False),  # a NUL: the loop (which cuts the name there)
        ([f"r/{i}/frame_{i}.json" for i in range(300)], b"", True),
    ],
)
def test_the_vectorised_directory_equals_the_loop(
    tmp_path: Path, names: list[str], comment: bytes, vectorised: bool
) -> None:
    path = tmp_path / "a.zip"
    with zipfile.ZipFile(path, "w") as z:
        for i, n in enumerate(names):
            info = zipfile.ZipInfo(n)
            info.comment = comment if i == 0 else b""
            z.writestr(info, json.dumps([i]).encode(), compress_type=zipfile.ZIP_DEFLATED)
    # (zipfile cuts a name at a NUL when writing: one put in by hand, the same length)
    path.write_bytes(path.read_bytes().replace(b"~NUL~", b"\0~~~~"))
    cd = _directory(path)
    fast = zipformat._directory_vectorised(cd, 0)
    assert (fast is not None) == vectorised
    loop = zipformat._directory_records(cd, 0)
    if fast is not None:
        assert fast[0] == loop[0] and fast[1] == loop[1] and list(fast[1]) == list(loop[1])
    names_read, entries = zipformat.read_zip_directory(path)
    assert names_read == loop[0] and entries == loop[1]
    with zipfile.ZipFile(path) as ref:
        assert names_read == ref.namelist()


def test_a_cut_or_padded_directory_goes_to_the_loop(tmp_path: Path) -> None:
    path = tmp_path / "a.zip"
    with zipfile.ZipFile(path, "w") as z:
        for i in range(5):
            z.writestr(f"r/{i}.json", b"[1]")
    cd = _directory(path)
    assert zipformat._directory_vectorised(cd, 0) is not None
    for odd in (cd[:-10], cd + b"\0" * 20, cd + b"\0" * 60, cd[:50], cd[:10]):
        assert zipformat._directory_vectorised(odd, 0) is None  # the loop decides
    with pytest.raises(zipfile.BadZipFile, match="Truncated"):
        zipformat._directory_records(cd + b"\0" * 20, 0)


# --- fingerprints taken by the workers ------------------------------------------------------


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_worker_fingerprints_a_take_as_the_parent_would(tmp_path: Path, jobs: int) -> None:
    src = tmp_path / "src"
    for take in ("take_0", "take_1", "take_2"):
        write_take(src, take=take)
    out = tmp_path / "out"
    result = ingest([src], out, jobs=jobs)
    assert {r.status for r in result.results} == {"ingested"}
    srcs, profiles = resolve_sources([src])
    layout = discover([s.names() for s in srcs], profiles, [p.name for p in profiles])
    for tf in layout.takes.values():
        rec = json.loads((out / "takes" / tf.take_id / "take.json").read_text())
        assert rec["input_fingerprint"] == _fingerprint(tf, srcs, TakeOptions())
    again = ingest([src], out, jobs=jobs)
    assert {r.status for r in again.results} == {"skipped"}


# --- members inflated by libdeflate, where installed ------------------------------------------


def _zlib_inflate(data: bytes, size: int) -> bytes:
    return zlib.decompressobj(-15).decompress(data, size)


@pytest.mark.skipif(zipformat._libdeflate is None, reason="libdeflate (deflate) not installed")
@pytest.mark.parametrize("n", [0, 1, 100, 10_000])
def test_libdeflate_inflates_as_zlib_does(n: int) -> None:
    payload = json.dumps([{"x0": i * 0.5, "name": f"bowl_{i}"} for i in range(n)]).encode()
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    stream = c.compress(payload) + c.flush()
    for size in {len(payload), max(len(payload) - 1, 0), len(payload) // 2, len(payload) + 7}:
        # (a directory that says less than the stream holds: the first `size` bytes, as zlib)
        assert zipformat._inflate(memoryview(stream), size) == _zlib_inflate(stream, size)
    assert type(zipformat._inflate(memoryview(stream), len(payload))) is bytes
    corrupt = bytes([stream[0] ^ 0xFF]) + stream[1:] if stream else b"\xff"
    try:
        want: bytes | type[zlib.error] = _zlib_inflate(corrupt, len(payload))
    except zlib.error:
        want = zlib.error
    if want is zlib.error:
        with pytest.raises(zlib.error):
            zipformat._inflate(memoryview(corrupt), len(payload))
    else:
        assert zipformat._inflate(memoryview(corrupt), len(payload)) == want


@pytest.mark.skipif(zipformat._libdeflate is None, reason="libdeflate (deflate) not installed")
def test_the_member_crc_is_zlib_s_crc32() -> None:
    """The reader checks members with libdeflate's CRC-32 where installed: the same value as
    :func:`zlib.crc32` (which :mod:`zipfile` checks) for every length and content."""
    rng = np.random.default_rng(0)
    for n in (0, 1, 3, 15, 16, 17, 63, 64, 65, 1000, 70_001):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert zipformat._crc32(data) == zlib.crc32(data)
        assert zipformat._crc32(memoryview(data)) == zlib.crc32(data)
    assert zipformat._crc32(bytearray(b"x" * 100)) == zlib.crc32(b"x" * 100)


def test_the_zip_reader_reads_the_same_with_and_without_libdeflate(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "a.zip"
    members = {f"r/{i}.json": json.dumps(list(range(i * 50))).encode() for i in range(20)}
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    with_lib = {n: ZipSource(path).read(n) for n in members}
    monkeypatch.setattr(zipformat, "_libdeflate", None)
    without = {n: ZipSource(path).read(n) for n in members}
    assert with_lib == without == members


def _zip_folder(folder: Path, path: Path) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(folder).as_posix())
    return path


@pytest.mark.parametrize("kind", ["zip", "folder"])
def test_a_take_s_fingerprint_is_the_digest_of_its_members_hints(tmp_path: Path, kind: str) -> None:
    """The digest a take.json records is, byte for byte, the one of before the hints were taken
    source by source (so takes ingested before are still skipped): sha256 of the options and
    profile, then one ``name NUL hint`` line per member in :meth:`TakeFiles.members` order."""
    src = tmp_path / "src"
    for take in ("take_0", "take_1"):
        write_take(src, take=take)
    path = _zip_folder(src, tmp_path / "a.zip") if kind == "zip" else src
    srcs, profiles = resolve_sources([path])
    layout = discover([s.names() for s in srcs], profiles, [p.name for p in profiles])
    options = TakeOptions()
    for tf in layout.takes.values():
        h = hashlib.sha256(f"{options.key()};{tf.profile.name}".encode())
        for si, n in tf.members():
            h.update(f"{n}\0{srcs[si].digest_hint(n)}\n".encode())
        assert _fingerprint(tf, srcs, options) == h.hexdigest()


@pytest.mark.filterwarnings("ignore:Duplicate name:UserWarning")
def test_a_zip_s_hints_in_one_call_equal_the_hints_one_by_one(tmp_path: Path) -> None:
    """Both directory readers: the columns of an ASCII directory, the records of another."""
    for names in (["r/a.json", "r/b.json", "r/a.json"], ["r/ünï.json", "r/b.json"]):
        z = tmp_path / f"{len(names)}.zip"
        with zipfile.ZipFile(z, "w") as out:
            for i, n in enumerate(names):
                out.writestr(n, json.dumps([i]))
        src = ZipSource(z)
        wanted = list(dict.fromkeys(src.names()))
        assert src.digest_hints(wanted) == [src.digest_hint(n) for n in wanted]
        with zipfile.ZipFile(z) as ref:  # the last record of a twice-written name, as zipfile
            assert [src.digest_hint(n) for n in wanted] == [
                f"crc32:{ref.getinfo(n).CRC:08x}:{ref.getinfo(n).file_size}" for n in wanted
            ]


@pytest.mark.parametrize("jobs", [1, 2])
def test_ingest_leaves_the_garbage_collector_as_it_found_it(tmp_path: Path, jobs: int) -> None:
    write_take(tmp_path / "src")
    assert gc.isenabled() and gc.get_freeze_count() == 0
    ingest([tmp_path / "src"], tmp_path / "out", jobs=jobs)
    assert gc.isenabled() and gc.get_freeze_count() == 0


@pytest.mark.parametrize("given", [True, False])
def test_a_folder_keeps_no_read_hints_after_a_take(tmp_path: Path, given: bool) -> None:
    """The hints a folder keeps from its reads are asked for by the take's fingerprint, or
    dropped when the fingerprint came with the take: none stay behind to grow with a run."""
    from bimacs_pipeline.ingest.run import _run_take

    write_take(tmp_path / "src")
    srcs, profiles = resolve_sources([tmp_path / "src"])
    layout = discover([s.names() for s in srcs], profiles, [p.name for p in profiles])
    (tf,) = layout.takes.values()
    fp = _fingerprint(tf, srcs, TakeOptions()) if given else None
    result = _run_take(tf, srcs, {}, tmp_path / "out", TakeOptions(), fp)
    assert result.status == "ingested"
    assert srcs[0]._read_hints == {}
    rec = json.loads((tmp_path / "out" / "takes" / tf.take_id / "take.json").read_text())
    assert rec["input_fingerprint"] == _fingerprint(tf, srcs, TakeOptions())
