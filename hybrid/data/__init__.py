"""Data: the ``Dataset`` of episodes, datasets on disk (Parquet chunks and a manifest), atomic files, and the
per-frame feature inputs shared by synthetic and recorded data; ``recorded/``: highD and NGSIM import and the
highD export."""
