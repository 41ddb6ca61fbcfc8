"""bimacs_pipeline: the dataset pipeline (ingest, preprocessing, relations, graph shards)."""

__version__ = "0.1.0"
