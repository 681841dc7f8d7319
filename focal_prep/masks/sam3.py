"""``sam3`` mask source: SAM 3 video (``Sam3VideoModel``) with one text prompt per entity phrase.

SAM 3 detects, tracks and re-associates objects by text by itself; this module streams the
episode through it in windows of ``window_frames`` frames (one session per window, frames on
CPU, so memory does not grow with the episode), keeps exactly one SAM 3 object per entity, and
reports the same QA flags as ``grounded-sam2`` (``tracking.track_qa``).

One object per entity: within a window the object of the entity's prompt with the highest
summed score is the entity's (with identical phrases, objects are handed out one-to-one by
score); from the second window on, the object that overlaps the entity's mask on the shared
first frame most wins, and a choice that overlaps it not at all while both are visible is
flagged as a track switch.

Offline limit: transformers' SAM 3 video post-processing uses a hub kernel
(``kernels-community/cv-utils``) for NMS, hole filling and sprinkle removal. Without the
``kernels`` package or without network access it logs a warning and skips them. Skipped NMS
means duplicate objects per prompt, which the one-object-per-entity rule above absorbs; skipped
hole filling leaves small holes and specks in masks (they remain in the output; the QA flags
do not detect them). Pre-fetch the kernel into the Hugging Face cache on a machine with network
access to get the full post-processing.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..sources import DatasetSource, EpisodeInfo
from .grounded_sam2 import check_model_folder, oom_guard, phrases_for, require_transformers
from .storage import EpisodeMasks
from .tracking import KeyframeEvent, QAParams, mask_iou, track_qa

ALGORITHM = "sam3-windows@1"


class Sam3Source:
    """``episode_masks(..., task=TaskSpec | None, phrases=dict | None)`` as for grounded-sam2."""

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "Sam3Source":
        return cls(params, config.path)

    def __init__(self, params: Any, resolve=lambda p: Path(p)) -> None:
        self.p = params
        self.model_dir = Path(resolve(params.model))

    def identity(self) -> dict[str, Any]:
        from ..hashing import checkpoint_sha256

        return {"kind": "sam3", "algorithm": ALGORITHM, "model_sha256": checkpoint_sha256(self.model_dir),
                "score_threshold": self.p.score_threshold, "window_frames": self.p.window_frames,
                "qa": {"low_score": self.p.low_score, "near_full_fraction": self.p.near_full_fraction}}

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        return {"phrases": dict(zip(task.entities, phrases_for(list(task.entities), task)))} if task is not None else {}

    def check(self, episodes: list[EpisodeInfo]) -> None:
        require_transformers(self.p)
        check_model_folder(self.model_dir, "stages.masks.model")

    def _models(self):
        from ..engine.models import shared_model, worker_device

        self.check([])
        device = worker_device(self.p.device)

        def build():
            from transformers import Sam3VideoModel, Sam3VideoProcessor

            return {"model": Sam3VideoModel.from_pretrained(self.model_dir).to(device).eval(),
                    "processor": Sam3VideoProcessor.from_pretrained(self.model_dir), "device": device}

        return shared_model({"kind": "sam3", "model": str(self.model_dir), "device": device}, build)

    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None, phrases: dict[str, str] | None = None) -> EpisodeMasks:
        shapes = {v: (episode.cameras[v].height, episode.cameras[v].width) for v in views}
        out = EpisodeMasks(episode.length, shapes)
        if not entities:
            return out
        ph = phrases_for(entities, task, phrases)
        models = self._models()
        qa = QAParams(near_full_fraction=self.p.near_full_fraction, low_score=self.p.low_score)
        for view in views:
            frames = source.frames(episode, view)
            hint = f"window of {self.p.window_frames} frames; lower window_frames"
            masks, events, n_windows = oom_guard(lambda: self.track_view(models, frames, ph), episode=episode.episode_index, view=view, hint=hint)
            out.source_qa[view] = {}
            for i, e in enumerate(entities):
                out.masks[(view, e)] = masks[i]
                out.source_qa[view][e] = track_qa(masks[i], [ev for ev in events if ev.track == i], n_windows, qa)
        return out

    def track_view(self, models: dict, frames: np.ndarray, phrases: list[str]):
        t, h, w = frames.shape[:3]
        n = len(phrases)
        masks = [np.zeros((t, h, w), bool) for _ in range(n)]
        events: list[KeyframeEvent] = []
        step = max(1, self.p.window_frames - 1)  # windows share one frame for hand-over
        starts = list(range(0, max(1, t - 1), step)) or [0]
        for s in starts:
            e = min(t - 1, s + self.p.window_frames - 1)
            objs = self._window(models, frames[s : e + 1], phrases)  # {phrase: {obj: (masks, scores)}}
            taken: set[tuple[str, int]] = set()
            for i, p in enumerate(phrases):
                cands = {o: v for o, v in objs.get(p, {}).items() if (p, o) not in taken}
                if not cands:
                    events.append(KeyframeEvent(s, i, "missed"))  # masks stay empty over this window
                    continue
                prev = masks[i][s] if s > 0 else None

                def rank(o):
                    m, sc = cands[o]
                    return (mask_iou(prev, m[0]) if prev is not None and prev.any() else 0.0, float(sc.sum()))

                best = max(sorted(cands), key=rank)
                taken.add((p, best))
                m, sc = cands[best]
                if prev is not None and prev.any() and m[0].any() and mask_iou(prev, m[0]) == 0.0:
                    events.append(KeyframeEvent(s, i, "switch", float(sc.max())))
                events.append(KeyframeEvent(s, i, "matched", float(sc[sc > 0].mean()) if (sc > 0).any() else 0.0))
                masks[i][s : e + 1] = m
        return masks, events, len(starts)

    def _window(self, models: dict, window: np.ndarray, phrases: list[str]) -> dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]:
        import torch

        proc, model = models["processor"], models["model"]
        n, h, w = window.shape[:3]
        sess = proc.init_video_session(video=list(window), inference_device=models["device"], video_storage_device="cpu")
        proc.add_text_prompt(inference_session=sess, text=list(dict.fromkeys(phrases)))
        per: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
        with torch.inference_mode():
            for out in model.propagate_in_video_iterator(inference_session=sess, max_frame_num_to_track=n - 1):
                r = proc.postprocess_outputs(sess, out)
                f = int(out.frame_idx)
                ids = [int(x) for x in r["object_ids"].tolist()]
                for p, pids in r["prompt_to_obj_ids"].items():
                    for oid in pids:
                        j = ids.index(int(oid))
                        score = float(r["scores"][j])
                        if score < self.p.score_threshold:
                            continue
                        ms, sc = per.setdefault(p, {}).setdefault(int(oid), (np.zeros((n, h, w), bool), np.zeros(n)))
                        ms[f] = r["masks"][j].cpu().numpy().astype(bool)
                        sc[f] = score
        del sess
        return per
