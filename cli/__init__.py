"""Command-line entry points: ``bimacs`` (dataset pipeline) and ``taskgraph`` (models)."""
