"""Samples on disk: the Sample record (sample), its protobuf codec (codec), the MCAP writer
(mcap_writer), shard sets and their manifest (shards), output folders and their lock (outdir),
atomic files (files).
"""
