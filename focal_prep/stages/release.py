"""release: the immutable, versioned target directory (SPEC 7-8), written once.

``<output_root>/releases/<name>/<version>/``; see ``focal_prep.release`` for the layout.
"""

from __future__ import annotations

import json
from typing import Any, Iterator

from ..config import RunConfig
from ..engine import Stage, UnitContext
from ..errors import ConfigError
from ..hashing import sha256_json
from ..provenance import code_version, library_versions
from ..release.layout import episode_fingerprints_digest, fingerprint_column
from ..release.writer import write_release
from .annotation_files import read_annotation
from .common import SCOPES


class ReleaseStage(Stage):
    name = "release"
    version = "2"  # 2: release layout @2 (per-episode provenance in episodes.parquet)

    def params(self, config: RunConfig) -> dict[str, Any]:
        p = config.stages.release
        if p is None:
            return {"release": None}
        return {"release": p.model_dump(mode="json"), "split": config.split.model_dump(mode="json")}

    def release_dir(self, config: RunConfig):
        p = config.stages.release
        return None if p is None else config.path(config.output_root) / "releases" / p.name / p.version

    def external_output_missing(self, config: RunConfig, fingerprint: str) -> str | None:
        d = self.release_dir(config)
        if d is None:
            return None
        m = d / "manifest.json"
        if not m.exists():
            return f"release folder {d} is missing"
        if json.loads(m.read_text()).get("release_fingerprint") != fingerprint:
            return f"release folder {d} holds another release"
        return None

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        cfg = ctx.config
        p = cfg.stages.release
        if p is None:
            raise ConfigError(f"{cfg.source_path}: stages.release: no release configured (name and version)")
        final = self.release_dir(cfg)
        episode_fps = {k: v for k, v in ctx.upstream_fingerprints.items() if isinstance(v, dict)}  # per-episode stages
        stage_fingerprints = {k: v if not isinstance(v, dict) else
                              {"episodes_column": fingerprint_column(k),
                               "digest": episode_fingerprints_digest(sorted((int(ep), fp) for ep, fp in v.items()))}
                              for k, v in sorted(ctx.upstream_fingerprints.items())}

        def episodes() -> Iterator[dict[str, Any]]:
            """Each episode's inputs, loaded when the writer reaches it (one in memory at a time)."""
            for e in sorted(ctx.episodes, key=lambda e: e.episode_index):
                ex = ctx.excluded.get(e.episode_index)
                ok = ex is None
                yield {
                    "info": e.summary(),  # what ingest recorded in episode.json, from the plan (no file read per episode)
                    "split": cfg.split.split_of(e.episode_index),
                    "views": list(cfg.views.geometry),
                    "annotation": read_annotation(ctx.upstream_all["annotate"][e.episode_index]) if ok else None,
                    "geometry": ctx.upstream_all["pool"][e.episode_index] / "geometry.npz" if ok else None,
                    "motion": ctx.upstream_all["pool"][e.episode_index] / "motion.npz" if ok else None,
                    "excluded": ex,
                    "stage_fingerprints": {k: v.get(str(e.episode_index)) for k, v in episode_fps.items()},
                }

        stats_dir = ctx.upstream["stats"]
        stats_info = json.loads((stats_dir / "stats.json").read_text())
        train = sorted(int(x) for x in stats_info.get("train_episodes", []))
        stats_info["train_episodes"] = {"count": len(train), "digest": episode_fingerprints_digest((e, "train") for e in train)}
        geo_rec = _record(ctx, "geometry")
        mot_rec = _record(ctx, "motion")
        ann_rec = _record(ctx, "annotate")
        mask_rec = _record(ctx, "masks")
        resolved = cfg.resolved()
        src = ctx.source
        manifest = {
            "name": p.name,
            "version": p.version,
            "code": code_version(),
            "libraries": library_versions(),
            "source": src.identity(),
            "config": resolved,
            "config_sha256": sha256_json(resolved),
            "stage_fingerprints": stage_fingerprints,
            "teachers": {"geometry": geo_rec["params"]["teacher"], "motion": mot_rec["params"]["teacher"]},
            "annotator": ann_rec["params"]["annotator"],
            "mask_source": mask_rec["params"]["source"],
            "targets": {
                "geometry": {"dim": 2048, "views": list(cfg.views.geometry), "definition": "SPEC 5 / Eq. 1: mean over valid views of the coverage-weighted mean of patch features"},
                "motion": {"dim": 256, "view": cfg.views.motion, "horizon": cfg.horizon, "clip_frames": cfg.clip_frames,
                           "clip_schedule": "t, then t + round(k*H/K) for k = 1..K", "definition": "SPEC 6 / Eq. 3 at time index 0"},
                "scopes": list(SCOPES),
                "invalid_rows": "exact zeros",
            },
            "statistics": stats_info,
            "excluded_episodes": {str(k): v for k, v in sorted(ctx.excluded.items())},
        }
        from ..engine.store import UnitStore

        return write_release(final, ctx.fingerprint, episodes(), stats_dir, manifest, p.shard_rows,
                             n_rows=sum(e.length for e in ctx.episodes), episode_stages=sorted(episode_fps),
                             owner=ctx.run_id or None, leftover=UnitStore(cfg.path(cfg.output_root)).temporary_dead)


def _record(ctx: UnitContext, stage: str) -> dict[str, Any]:
    d = ctx.upstream_all.get(stage)
    unit = next(iter(d.values())) if d else ctx.upstream[stage]
    return json.loads((unit / "record.json").read_text())["inputs"]
