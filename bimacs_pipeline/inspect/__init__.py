"""Looking at the data: ``bimacs stats``, ``bimacs validate`` and ``bimacs show``.

Read-only layers over both kinds of folder the pipeline writes, an ingested dataset
(``manifest.json``) and a shard folder (``shards.json``): :mod:`.source` (one :class:`TakeView`
of a take from either), :mod:`.stats` / :mod:`.stats_report` (summary tables, markdown, figure),
:mod:`.validate` (schema, checksums and cross-table consistency) and :mod:`.show` (one take at
one frame as a figure). Nothing in the pipeline's stages imports this package
(an import-linter contract). See ``docs/inspect.md``.
"""
