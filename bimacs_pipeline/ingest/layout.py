"""Finding takes in sources by folder names, never by fixed root paths.

The ``<subject>/<task>/<take>`` levels are recognised wherever they sit inside a source, so the
unverified root folder of each KIT zip, the ZED ``zed_data/zed_derived_data/`` prefix and the
OptiTrack ``subject0`` vs ``subject_0`` spellings all resolve to the same take key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from bimacs_pipeline.ingest.profiles import SourceProfile, canonical_subject, canonical_take

#: <subject>/<task>/<take> followed by a frame file, the ground-truth file or metadata.csv
_MEMBER = re.compile(
    r"(?:^|/)(?P<subject>subject_?\d+)/(?P<task>[^/]+)/(?P<take>take_?\d+)"
    r"(?:/(?P<kind>3d_objects|spatial_relations)/frame_(?P<frame>\d+)\.json"
    r"|(?P<gt>\.json)"
    r"|/(?:rgb/)?(?P<meta>metadata\.csv))$"
)
_CAM_NORM = re.compile(r"(?:^|/)[^/]*cam_norm[^/]*\.json$")

Member = tuple[int, str]  # (source index, member name)


@dataclass
class TakeFiles:
    """Every input member of one take, across all sources."""

    dataset: str
    profile: SourceProfile
    subject: str
    task: str
    take: str
    objects: dict[int, Member] = field(default_factory=dict)
    relations: dict[int, Member] = field(default_factory=dict)
    ground_truth: list[Member] = field(default_factory=list)
    metadata: Member | None = None

    @property
    def take_id(self) -> str:
        return f"{self.dataset}/{self.subject}/{self.task}/{self.take}"

    def members(self) -> list[Member]:
        out = sorted(self.objects.values()) + sorted(self.relations.values())
        out += sorted(self.ground_truth)
        if self.metadata is not None:
            out.append(self.metadata)
        return out


@dataclass
class Layout:
    takes: dict[str, TakeFiles]
    cam_norm: list[Member]
    ignored: int  # JSON/CSV members that are not part of any take


def discover(
    names_per_source: list[list[str]], profiles: list[SourceProfile], datasets: list[str]
) -> Layout:
    """Group the members of all sources into takes keyed by ``dataset/subject/task/take``."""
    takes: dict[str, TakeFiles] = {}
    cam_norm: list[Member] = []
    ignored = 0
    for si, names in enumerate(names_per_source):
        for name in names:
            m = _MEMBER.search(name)
            if m is None:
                if _CAM_NORM.search(name):
                    cam_norm.append((si, name))
                else:
                    ignored += 1
                continue
            subject = canonical_subject(m["subject"])
            take = canonical_take(m["take"])
            assert subject is not None and take is not None  # the regex admits only these
            key = f"{datasets[si]}/{subject}/{m['task']}/{take}"
            tf = takes.get(key)
            if tf is None:
                tf = takes[key] = TakeFiles(datasets[si], profiles[si], subject, m["task"], take)
            if m["kind"] == "3d_objects":
                tf.objects[int(m["frame"])] = (si, name)
            elif m["kind"] == "spatial_relations":
                tf.relations[int(m["frame"])] = (si, name)
            elif m["gt"]:
                tf.ground_truth.append((si, name))
            else:
                tf.metadata = (si, name)
    return Layout(dict(sorted(takes.items())), cam_norm, ignored)
