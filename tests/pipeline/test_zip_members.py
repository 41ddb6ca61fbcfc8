"""A member ingest cannot read as data (the encryption flag set, an unknown compression
method, JSON nested past any reader's depth) fails its take with one message naming the
archive, the member and why: never an "unexpected" error with a traceback in the manifest."""

from __future__ import annotations

import shutil

import pytest

from bimacs_pipeline.ingest.manifest import read_manifest
from bimacs_pipeline.ingest.run import ingest
from tests._synth import synth_release

ZIP = "bimacs_derived_data_3d_objects.zip"


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return synth_release(tmp_path_factory.mktemp("zipm") / "rel", 1, 1, 8)


def _flag_encrypted(data: bytearray) -> None:
    for sig, flag_at in ((b"PK\x01\x02", 8), (b"PK\x03\x04", 6)):  # central and local header
        i = data.find(sig)
        data[i + flag_at] |= 1


def _unknown_method(data: bytearray) -> None:
    for sig, method_at in ((b"PK\x01\x02", 10), (b"PK\x03\x04", 8)):
        i = data.find(sig)
        data[i + method_at : i + method_at + 2] = (99).to_bytes(2, "little")


@pytest.mark.parametrize("damage,words", [
    (_flag_encrypted, "an encrypted zip member"),
    (_unknown_method, "zip compression method 99 is not supported"),
])  # fmt: skip
def test_an_unreadable_member_fails_its_take_in_one_message(release, tmp_path, damage, words):
    rel = tmp_path / "rel"
    shutil.copytree(release, rel)
    data = bytearray((rel / ZIP).read_bytes())
    damage(data)
    (rel / ZIP).write_bytes(bytes(data))
    ingest([rel], tmp_path / "ds", name="synth", jobs=1)
    (failed,) = read_manifest(tmp_path / "ds").data["failed"]
    msg = failed["error"]
    assert msg.startswith(f"{rel / ZIP}:") and "3d_objects/frame_0.json: " + words in msg, msg
    assert "unexpected" not in msg and "Traceback" not in msg and "\n" not in msg


def test_a_deeply_nested_frame_file_fails_its_take_naming_it(release, tmp_path):
    """200,000 nested lists: orjson refuses them, the standard library's reader would recurse
    past Python's limit; the take fails naming the file, in one line."""
    import zipfile

    rel = tmp_path / "rel"
    shutil.copytree(release, rel)
    with zipfile.ZipFile(release / ZIP) as z:
        members = {n: z.read(n) for n in z.namelist()}
    with zipfile.ZipFile(rel / ZIP, "w") as z:
        for n, data in members.items():
            z.writestr(n, b"[" * 200_000 + b"]" * 200_000 if n.endswith("frame_3.json") else data)
    ingest([rel], tmp_path / "ds", name="synth", jobs=1)
    (failed,) = read_manifest(tmp_path / "ds").data["failed"]
    assert failed["error"].endswith("3d_objects/frame_3.json: JSON nested too deeply (a frame "
                                    "file is a list of flat objects)"), failed["error"]  # fmt: skip


@pytest.mark.parametrize("kind", ["symlink", "hardlink"])
def test_a_link_member_of_a_tar_fails_its_take_as_a_link(tmp_path, kind):
    """A frame file archived as a link (to another frame, or outside the archive) is refused as
    a link, naming the member and where it points; it is never followed nor called missing."""
    import io
    import tarfile

    rel = synth_release(tmp_path / "rel", 1, 1, 8, fmt="dir")
    tar_path = tmp_path / "release.tar"
    with tarfile.open(tar_path, "w") as tar:
        for p in sorted(rel.rglob("*")):
            name = p.relative_to(tmp_path).as_posix()
            if p.is_file() and name.endswith("3d_objects/frame_2.json"):
                info = tarfile.TarInfo(name)
                info.type = tarfile.SYMTYPE if kind == "symlink" else tarfile.LNKTYPE
                info.linkname = "/etc/passwd" if kind == "symlink" else name.replace("_2", "_1")
                tar.addfile(info)
            elif p.is_file():
                tar.addfile(tar.gettarinfo(p, name), io.BytesIO(p.read_bytes()))
    ingest([tar_path], tmp_path / "ds", source="kit", name="synth", jobs=1)
    (failed,) = read_manifest(tmp_path / "ds").data["failed"]
    assert "3d_objects/frame_2.json: a link in the archive (to " in failed["error"], failed
    assert "missing" not in failed["error"]
