"""stats: per branch, scope and dimension over the valid rows of the training split (SPEC 7).

Merges the per-episode moments the pool stage stored (float64, Chan's
update); population std floored at ``std_floor``; the floored dimensions are listed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..atomic import write_json_atomic, write_npz_atomic
from ..config import RunConfig
from ..engine import Stage, UnitContext
from ..errors import DataError
from ..math.stats import Moments, finalize
from .common import SCOPES

BRANCHES = {"geometry": ("geometry.npz", 2048), "motion": ("motion.npz", 256)}
TRAIN = "train"


class StatsStage(Stage):
    name = "stats"
    version = "1"
    reads = {"pool": tuple(f for f, _ in BRANCHES.values())}

    def params(self, config: RunConfig) -> dict[str, Any]:
        return {"std_floor": config.stages.stats.std_floor, "split": config.split.model_dump(mode="json"), "train_split": TRAIN}

    def run(self, ctx: UnitContext) -> dict[str, Any]:
        cfg = ctx.config
        train = [e.episode_index for e in ctx.episodes if cfg.split.split_of(e.episode_index) == TRAIN and e.episode_index not in ctx.excluded]
        if not train:
            raise DataError(f"the train split is empty (split: {cfg.split.model_dump(mode='json')}, excluded: {sorted(ctx.excluded)})", file=str(cfg.source_path), field="split")
        arrays: dict[str, np.ndarray] = {}
        info: dict[str, Any] = {"train_episodes": train, "std_floor": ctx.params["std_floor"], "branches": {}}
        for branch, (fname, _dim) in BRANCHES.items():
            info["branches"][branch] = {}
            merged: dict[str, Moments | None] = {s: None for s in SCOPES}
            for e in train:  # one episode's moments at a time: memory does not grow with the dataset
                with np.load(ctx.upstream_all["pool"][e] / fname, allow_pickle=False) as z:  # one open per episode, only the moments read
                    for s in SCOPES:
                        pm = Moments.from_arrays({k: z[f"moments|{s}|{k}"] for k in ("count", "mean", "m2")})
                        merged[s] = pm if merged[s] is None else merged[s].merge(pm)  # type: ignore[union-attr]
            for s in SCOPES:
                m = merged[s]
                assert m is not None
                if m.count == 0:
                    mean, std, floored = np.zeros_like(m.mean), np.ones_like(m.mean), []
                else:
                    f = finalize(m, ctx.params["std_floor"])
                    mean, std, floored = f["mean"], f["std"], f["floored_dims"]
                arrays[f"{branch}|{s}|mean"] = mean.astype(np.float64)
                arrays[f"{branch}|{s}|std"] = np.asarray(std, dtype=np.float64)
                info["branches"][branch][s] = {"count": m.count, "floored_dims": floored, "usable": m.count > 0}
        write_npz_atomic(ctx.out_dir / "stats.npz", arrays)
        write_json_atomic(ctx.out_dir / "stats.json", info)
        return {b: {s: v["count"] for s, v in d.items()} for b, d in info["branches"].items()}
