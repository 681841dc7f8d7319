"""``grounded-sam2`` mask source: GroundingDINO boxes on keyframes prompt SAM 2 video propagation.

Both models are the transformers implementations (``GroundingDinoForObjectDetection``,
``Sam2VideoModel``) loaded from local ``from_pretrained`` folders named in the config (extra
``segment``). The tracking logic (keyframes, one-to-one association, re-acquisition, backward
fill, QA flags) is ``tracking.track_episode``; this module only supplies the two callables:

* detect(k): GroundingDINO on frame k with the prompt "phrase a. phrase b. ..." (the task's
  detection phrases, ``TaskSpec.phrase``);
* propagate(start, end, prompts, reverse): a *fresh* SAM 2 video session over frames
  start..end only, prompted with boxes / carried-over masks at its anchor frame.

Memory: the decoded episode stays in CPU memory as uint8; a SAM 2 session holds one window
(``keyframe_interval`` + 1 frames, ``video_storage_device="cpu"``), and is dropped before the
next window, so model memory does not grow with the episode length (transformers' session keeps
every processed frame's outputs, which is why one session per whole episode is not used).
Models are built once per worker process (``engine.models.shared_model``) on
``engine.models.worker_device()``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError, TransientError
from ..hashing import checkpoint_sha256
from ..sources import DatasetSource, EpisodeInfo
from .storage import EpisodeMasks
from .tracking import AssociationParams, Detection, Prompt, QAParams, episode_track_qa, keyframes_for, track_episode

ALGORITHM = "keyframe-association@1"


def require_transformers(params: Any) -> None:
    """The central missing-extra check (``focal_prep.components``), also where a source is
    built outside a plan."""
    from ..components import require_installed
    from ..config import MASK_SOURCES

    require_installed("stages.masks.source", MASK_SOURCES, params)


def check_model_folder(path: Path, what: str) -> None:
    if not (path.is_dir() and (path / "config.json").exists()):
        raise ConfigError(f"{what}: {path} is not a from_pretrained model folder (no config.json)")


def phrases_for(entities: list[str], task: Any = None, phrases: dict[str, str] | None = None) -> list[str]:
    """Detection phrase per entity: ``phrases`` first, then the task manifest's
    (``TaskSpec.phrase``), else the entity name with underscores as spaces."""
    out = []
    for e in entities:
        if phrases and e in phrases:
            out.append(phrases[e])
        elif task is not None:
            out.append(task.phrase(e))
        else:
            out.append(e.replace("_", " "))
    return out


def oom_guard(fn, *, episode: int, view: str, hint: str):
    """Run ``fn``; a CUDA out-of-memory becomes a TransientError naming the episode and view
    (retried, never cached as the episode's exclusion: the episode is not at fault)."""
    import torch

    try:
        return fn()
    except torch.OutOfMemoryError:
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        raise TransientError(f"episode {episode}, view {view!r}: CUDA out of memory while segmenting ({hint})") from None


class GroundedSam2Source:
    """See the module docstring. ``episode_masks(..., task=TaskSpec | None, phrases=dict | None)``:
    the masks stage passes the episode's TaskSpec so that manifest phrases are used."""

    @classmethod
    def from_params(cls, params: Any, config: Any) -> "GroundedSam2Source":
        return cls(params, config.path)

    def __init__(self, params: Any, resolve=lambda p: Path(p)) -> None:
        self.p = params
        self.detector_dir = Path(resolve(params.detector))
        self.segmenter_dir = Path(resolve(params.segmenter))

    # -- identity (never loads a model) ------------------------------------------------------
    def identity(self) -> dict[str, Any]:
        p = self.p
        return {
            "kind": "grounded-sam2",
            "algorithm": ALGORITHM,
            "detector_sha256": checkpoint_sha256(self.detector_dir),
            "segmenter_sha256": checkpoint_sha256(self.segmenter_dir),
            "box_threshold": p.box_threshold,
            "text_threshold": p.text_threshold,
            "keyframe_interval": p.keyframe_interval,
            "association": {"min_iou": p.min_iou, "label_weight": p.label_weight, "min_label_similarity": p.min_label_similarity},
            "dtype": p.dtype,
            "qa": {"low_score": p.low_score, "near_full_fraction": p.near_full_fraction},
        }

    def episode_inputs(self, episode: EpisodeInfo, task: Any = None) -> dict[str, Any]:
        return {"phrases": dict(zip(task.entities, phrases_for(list(task.entities), task)))} if task is not None else {}

    def check(self, episodes: list[EpisodeInfo]) -> None:
        require_transformers(self.p)
        check_model_folder(self.detector_dir, "stages.masks.detector")
        check_model_folder(self.segmenter_dir, "stages.masks.segmenter")

    # -- models ------------------------------------------------------------------------------
    def _models(self):
        from ..engine.models import shared_model, worker_device

        self.check([])
        device = worker_device(self.p.device)
        key = {"kind": "grounded-sam2", "detector": str(self.detector_dir), "segmenter": str(self.segmenter_dir), "device": device, "dtype": self.p.dtype}

        def build():
            import torch
            from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor, Sam2VideoModel, Sam2VideoProcessor

            dtype = getattr(torch, self.p.dtype)
            det = GroundingDinoForObjectDetection.from_pretrained(self.detector_dir).to(device).eval()
            seg = Sam2VideoModel.from_pretrained(self.segmenter_dir).to(device, dtype=dtype).eval()
            return {
                "detector": det, "detector_processor": GroundingDinoProcessor.from_pretrained(self.detector_dir),
                "segmenter": seg, "segmenter_processor": Sam2VideoProcessor.from_pretrained(self.segmenter_dir),
                "device": device, "dtype": dtype,
            }

        return shared_model(key, build)

    # -- masks -------------------------------------------------------------------------------
    def episode_masks(self, source: DatasetSource, episode: EpisodeInfo, views: list[str], entities: list[str], task: Any = None, phrases: dict[str, str] | None = None) -> EpisodeMasks:
        shapes = {v: (episode.cameras[v].height, episode.cameras[v].width) for v in views}
        out = EpisodeMasks(episode.length, shapes)
        if not entities:
            return out
        ph = phrases_for(entities, task, phrases)
        models = self._models()
        qa_params = QAParams(near_full_fraction=self.p.near_full_fraction, low_score=self.p.low_score)
        for view in views:
            frames = source.frames(episode, view)  # uint8 [T, H, W, 3], CPU
            hint = f"window of {self.p.keyframe_interval + 1} frames at {shapes[view][1]}x{shapes[view][0]}; lower keyframe_interval or use dtype bfloat16"
            result = oom_guard(lambda: self.track_view(models, frames, ph), episode=episode.episode_index, view=view, hint=hint)
            for i, e in enumerate(entities):
                out.masks[(view, e)] = result.masks[i]
            out.source_qa[view] = episode_track_qa(result, entities, qa_params)
        return out

    def track_view(self, models: dict, frames: np.ndarray, phrases: list[str]):
        t, h, w = frames.shape[:3]
        p = self.p
        assoc = AssociationParams(min_iou=p.min_iou, label_weight=p.label_weight, min_label_similarity=p.min_label_similarity)
        return track_episode(
            t, (h, w), phrases, keyframes_for(t, p.keyframe_interval),
            detect=lambda k: self.detect(models, frames[k], phrases),
            propagate=lambda s, e, prompts, rev: self.propagate(models, frames[s : e + 1], prompts, rev),
            params=assoc,
        )

    def detect(self, models: dict, frame: np.ndarray, phrases: list[str]) -> list[Detection]:
        import torch

        proc, det = models["detector_processor"], models["detector"]
        text = ". ".join(dict.fromkeys(p.lower() for p in phrases)) + "."
        inputs = proc(images=[frame], text=[text], return_tensors="pt").to(models["device"])
        with torch.inference_mode():
            outputs = det(**inputs)
        r = proc.post_process_grounded_object_detection(
            outputs, inputs["input_ids"], threshold=self.p.box_threshold, text_threshold=self.p.text_threshold, target_sizes=[frame.shape[:2]]
        )[0]
        labels = r["text_labels"] if "text_labels" in r else r["labels"]
        return [Detection(tuple(float(v) for v in b.tolist()), float(s), str(lab)) for b, s, lab in zip(r["boxes"], r["scores"], labels)]

    def propagate(self, models: dict, window: np.ndarray, prompts: dict[int, Prompt], reverse: bool) -> dict[int, np.ndarray]:
        import torch

        proc, seg = models["segmenter_processor"], models["segmenter"]
        n, h, w = window.shape[:3]
        sess = proc.init_video_session(video=list(window), inference_device=models["device"], video_storage_device="cpu", dtype=models["dtype"])
        anchor = n - 1 if reverse else 0
        boxes = {t: pr.box for t, pr in prompts.items() if pr.box is not None}
        masks = {t: pr.mask for t, pr in prompts.items() if pr.box is None and pr.mask is not None}
        if boxes:
            proc.add_inputs_to_inference_session(
                inference_session=sess, frame_idx=anchor, obj_ids=[t + 1 for t in boxes], input_boxes=[[list(b) for b in boxes.values()]]
            )
        if masks:
            proc.add_inputs_to_inference_session(
                inference_session=sess, frame_idx=anchor, obj_ids=[t + 1 for t in masks], input_masks=[m.astype(np.float32) for m in masks.values()]
            )
        out = {t: np.zeros((n, h, w), bool) for t in prompts}
        with torch.inference_mode():
            seg(inference_session=sess, frame_idx=anchor)
            for o in seg.propagate_in_video_iterator(sess, start_frame_idx=anchor, max_frame_num_to_track=n - 1, reverse=reverse):
                m = proc.post_process_masks([o.pred_masks], original_sizes=[[h, w]], binarize=True)[0]  # [objs, 1, H, W]
                for j, oid in enumerate(o.object_ids):
                    out[int(oid) - 1][o.frame_idx] = m[j, 0].cpu().numpy().astype(bool)
        del sess
        return out
