"""The ingest stage: release files -> canonical per-take tables and the dataset manifest.

Read bottom-up: :mod:`.sources` (folders and archives as flat member lists), :mod:`.profiles`
(what each recorded variant's files mean), :mod:`.layout` (members grouped into takes by folder
names), :mod:`.parse` / :mod:`.labels` (frame files and ground truth decoded), :mod:`.canonical`
(canonical metres and instance tracks), :mod:`.take` (one take's tables written), :mod:`.run`
(the driver, ``bimacs ingest``), :mod:`.manifest` (the dataset index) and :mod:`.takearrays`
(an ingested take read back as arrays, what the later stages consume).
"""
