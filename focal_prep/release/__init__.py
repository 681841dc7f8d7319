"""Releases: the immutable, versioned target directories trainers consume.

Layout (docs/release-format.md)::

    manifest.json                       provenance, counts, statistics index, file list (constant size)
    episodes.parquet                    one row per source episode: fingerprints, split, exclusion,
                                        annotation provenance
    rows.parquet                        one row per source frame: keys, split, subtask text,
                                        entities, validity, mask masses
    stats.npz                           train-split mean/std per branch and scope (float64)
    shards/<branch>_<scope>-<n>.npy     raw float32 targets, row ranges in the manifest
"""

from .reader import ReleaseReader

__all__ = ["ReleaseReader"]
