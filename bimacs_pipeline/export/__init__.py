"""Taking the data elsewhere: ingested datasets in other projects' formats.

:mod:`.lerobot` writes the LeRobot dataset format v3.0 (``bimacs export-lerobot``). Nothing in the
pipeline's stages imports this package (an import-linter contract). See ``docs/inspect.md``.
"""
