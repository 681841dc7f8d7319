"""How right are the labels: metrics of subtask boundaries and entity masks against a reference.

``boundaries`` and ``masks`` are pure (numpy + scipy, no files, no models): the review page and
the benchmarks import them. ``commands`` reads a run's caches and ground-truth files for
``focal-prep eval``; ``report`` draws the offline HTML report (matplotlib, the ``report`` extra).
"""

from .boundaries import Segmentation, boundary_scores, episode_metrics, match_boundaries, summarize

__all__ = ["Segmentation", "boundary_scores", "episode_metrics", "match_boundaries", "summarize"]
