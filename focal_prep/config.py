"""Run configuration (one YAML per dataset) and task manifests, strictly validated.

Unknown keys are rejected and every error names the file and the dotted field path.
Paths inside a config are relative to the config file (resolved with ``RunConfig.path``; kept
as written so that fingerprints do not depend on where a checkout lives). Secrets never live in a config: a
backend that needs an API key names the *environment variable* that holds it.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .components import Backend, ComponentParams, Registry
from .errors import ConfigError


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FileConfig(Strict):
    """A config read from a YAML file: its paths are relative to that file."""

    source_path: Path | None = Field(None, exclude=True)  # set by the loader, not by users

    def path(self, p: Path) -> Path:
        """A path from the config, resolved against the config file's folder."""
        if p.is_absolute() or self.source_path is None:
            return p
        return (self.source_path.parent / p).resolve()


# ----------------------------------------------------------------------------- dataset


class DatasetConfig(Strict):
    root: Path = Field(description="Local LeRobot dataset folder (never modified).")
    repo_id: str = Field("local/dataset", description="Name recorded in provenance.")
    format: Literal["auto", "v3.0", "v2.1", "v2.0"] = "auto"
    timestamp_tolerance_s: float = Field(1e-3, gt=0, description="Allowed |timestamp - frame_index/fps|.")
    video_backend: Literal["pyav", "torchcodec", "auto"] = Field(
        "pyav", description="pyav (bundled FFmpeg: the same pixels everywhere), torchcodec (needs a system FFmpeg), auto"
    )


class ViewsConfig(Strict):
    geometry: list[str] = Field(min_length=1, description="Ordered views for VGGT; the first is its reference frame.")
    motion: str = Field(description="The agent view used by the motion teacher.")

    @field_validator("geometry")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"views repeat: {v}")
        return v


class SplitConfig(Strict):
    default: str = Field("train", description="Split of every episode not listed in `assign`.")
    assign: dict[str, list[int]] = Field(default_factory=dict, description="split name -> episode indices")

    @model_validator(mode="after")
    def _disjoint(self) -> "SplitConfig":
        for name in [self.default, *self.assign]:
            if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
                raise ValueError(f"split name {name!r} must be letters, digits, '.', '_' or '-' (e.g. train, val)")
        seen: dict[int, str] = {}
        for name, eps in self.assign.items():
            for e in eps:
                if e in seen and seen[e] != name:
                    raise ValueError(f"episode {e} is in both split {seen[e]!r} and {name!r}")
                seen[e] = name
        return self

    def split_of(self, episode_index: int) -> str:
        for name, eps in self.assign.items():
            if episode_index in eps:
                return name
        return self.default


# ----------------------------------------------------------------------------- stages


class IngestParams(Strict):
    decode_check: bool = Field(True, description="Decode every frame once to catch corrupt images early.")


# Pluggable components (focal_prep/components.py): each backend has its own config class with a
# `Literal` discriminator and only its own fields, on a small base with the fields its kind
# shares; the stage's field is the discriminated union of the kind's registry (defined below
# each kind). A new backend: one module, one config class here, one registry line.

# --- annotators: `stages.annotate: {annotator: NAME, <its fields>, review: ...}` -------------


class AnnotateCommon(ComponentParams):
    """Fields every annotator has (review decisions apply to any annotator's output)."""

    discriminator: ClassVar[str] = "annotator"
    model_requests_per_episode: ClassVar[int] = 0  # model requests per episode, for `focal-prep plan`

    annotator: str = Field(description="the backend (one of its registry's names)")
    review: Path | None = Field(None, description="review file (focal-prep review): accept/reject/edit per episode")
    review_state: Literal["accepted", "rejected", "unreviewed"] = "unreviewed"


class ManualAnnotatorParams(AnnotateCommon):
    annotator: Literal["manual"] = "manual"
    path: Path = Field(description="Annotation file (JSON), format in docs/annotations.md.")


class GripperEventsParams(Strict):
    """The gripper signal (also the VLM annotator's snapping signal)."""

    state_key: str = "state"
    gripper_dims: list[int] = Field(default_factory=lambda: [-2, -1], description="State dims of the gripper fingers.")
    reduce: Literal["spread", "mean"] = Field(
        "spread", description="spread: max - min over the dims (finger distance; LIBERO and robosuite fingers have opposite signs); mean"
    )
    closing: Literal["decreasing", "increasing"] = Field(
        "decreasing", description="Whether the finger signal shrinks or grows while the gripper closes."
    )
    smooth_frames: int = Field(3, ge=1)
    min_gap_frames: int = Field(3, ge=1, description="Events closer than this are merged.")


class GripperEventsAnnotatorParams(AnnotateCommon, GripperEventsParams):
    annotator: Literal["gripper-events"] = "gripper-events"


# --- sim-events annotator (issue 26): simulator contacts and joints -> subtask boundaries
class SimEventsAnnotatorParams(AnnotateCommon):
    """focal_prep/annotators/sim_events.py; the rules are in docs/annotations.md. The raw-state
    fields left unset are taken from ``stages.masks`` when that is a ``replay`` source."""

    annotator: Literal["sim-events"] = "sim-events"
    format: Literal["robomimic-hdf5", "robocasa-extras"] | None = Field(None, description="Layout of the recorded states (docs/replay.md); default: stages.masks.format.")
    path: Path | None = Field(None, description="The HDF5 file or the folder holding extras/; default: stages.masks.path.")
    entities: dict[str, list[str]] | None = Field(None, description="Entity -> body-name prefixes (with their subtrees); default: stages.masks.entities.")
    asset_paths: list[str] | None = Field(None, description="Folders searched for meshes the XML names; default: stages.masks.asset_paths.")
    episode_map: Literal["index", "actions"] | None = Field(None, description="index: episode i is the i-th raw demo (checked against the raw actions when both have them); actions: matched by actions. Default: stages.masks.episode_map, else index.")
    actions_key: str = Field("actions", description="The dataset's action column compared with the raw actions.")
    match_threshold: float = Field(1e-4, ge=0, description="Mean |action difference| under which a raw demo is the episode's.")
    offset: int = Field(0, description="Dataset frame t shows recorded state t + offset.")
    fingers: list[list[str]] = Field(
        default_factory=lambda: [["leftfinger", "finger_joint1_tip"], ["rightfinger", "finger_joint2_tip"]], min_length=2, max_length=2,
        description="Per finger, substrings of its body names (robosuite and LIBERO Panda grippers by default).")
    gripper: list[str] = Field(default_factory=lambda: ["gripper"], min_length=1, description="Substrings of the gripper's body names (touching it does not support an object).")
    lift_height_m: float = Field(0.002, ge=0, description="grasp(x) of a movable x: x has risen this far above where it was when both fingers first touched it.")
    min_frames: int = Field(2, ge=1, description="A contact or relation must hold (or stop) this many frames to count: shorter flickers are ignored.")
    open_fraction: float = Field(0.6, gt=0, le=1, description="An articulation is open past this fraction of its joint range away from its model (closed) position.")
    close_fraction: float = Field(0.05, ge=0, lt=1, description="... and closed within this fraction of it.")
    approach_tolerance_m: float = Field(5e-4, ge=0, description="approach(x): how much the gripper-to-x distance may grow in a frame and still count as approaching.")

    @model_validator(mode="after")
    def _fractions(self) -> "SimEventsAnnotatorParams":
        if self.close_fraction >= self.open_fraction:
            raise ValueError(f"close_fraction {self.close_fraction} must be below open_fraction {self.open_fraction}")
        return self


# --- vlm annotator (issue 13) ------------------------------------------------------------
class VLMSamplingParams(Strict):
    """Decoding parameters: part of the model identity and of every cache key."""

    temperature: float = Field(0.0, ge=0)
    top_p: float = Field(1.0, gt=0, le=1)
    max_tokens: int = Field(1024, ge=1)
    seed: int = 0


class VLMSpawnParams(Strict):
    """Servers that ``focal-prep run`` starts on this machine's loopback before the annotate
    units run and stops after the run (also on Ctrl-C, an error, or the run being killed):
    ``count`` processes serving the annotator's ``model`` folder, server i on 127.0.0.1:port+i."""

    server: Literal["vllm", "transformers", "command"] = Field(
        "vllm", description="vllm: `vllm serve`; transformers: `transformers serve`; command: `command` below (SGLang, a script)"
    )
    count: int = Field(1, ge=1, le=64, description="server processes")
    port: int = Field(8000, ge=1024, le=65535, description="server i listens on 127.0.0.1:port+i")
    gpus_per_server: int | None = Field(None, ge=0, description="server i sees GPUs i*N..i*N+N-1 of this machine's (CUDA_VISIBLE_DEVICES); None: all")
    executable: str | None = Field(None, description="vllm / transformers executable (default: beside this Python, else on PATH); vLLM usually lives in its own environment")
    args: list[str] = Field(default_factory=list, description="extra arguments, e.g. [--max-model-len, '16384']")
    command: list[str] | None = Field(None, description="server `command`: the command line; {host}, {port} and {model} are filled in")
    env: dict[str, str] = Field(default_factory=dict, description="extra environment variables of the server processes")
    startup_timeout_s: float = Field(900.0, gt=0, description="until every server answers GET /v1/models")

    @model_validator(mode="after")
    def _command(self) -> "VLMSpawnParams":
        if (self.server == "command") != (self.command is not None):
            raise ValueError("`command` goes with server: command (and only there)")
        return self


class VLMAnnotatorParams(AnnotateCommon):
    model_requests_per_episode: ClassVar[int] = 1

    annotator: Literal["vlm"] = "vlm"
    backend: Literal["openai", "transformers"] = Field(
        "openai", description="openai: any OpenAI-compatible server (vLLM, SGLang, transformers serve, hosted); transformers: in-process"
    )
    model: str = Field(description="openai: the served model name (with `spawn`: a local folder); transformers: a local from_pretrained folder (relative to the config)")
    base_url: str | list[str] | None = Field(None, description="openai: e.g. http://127.0.0.1:8000/v1, or a list of servers (requests go round-robin)")
    spawn: VLMSpawnParams | None = Field(None, description="openai: servers `focal-prep run` starts and stops (instead of base_url)")
    api_key_env: str | None = Field(None, description="openai: NAME of the environment variable holding the API key (never the key)")
    prompt: str = Field("vlm_subtasks_v1", description="prompt template in focal_prep/annotators/prompts/")
    views: list[str] = Field(min_length=1, description="camera keys tiled side by side in each contact-sheet tile")
    sample_fps: float = Field(2.0, gt=0, description="frames per second sampled into the contact sheets")
    max_frames: int = Field(48, ge=2, description="at most this many sampled frames (evenly thinned)")
    tile_size: int = Field(160, ge=32, description="side of one view in a tile, pixels")
    tiles_per_sheet: int = Field(12, ge=1)
    sheet_columns: int = Field(4, ge=1)
    vocabulary: Literal["closed", "open"] = Field(
        "closed", description="closed: entities must be the manifest's names (simulators); open: free phrases (real data)"
    )
    structured_output: Literal["response_format", "vllm", "none"] = Field(
        "response_format", description="response_format: json_schema; vllm: also `structured_outputs` in extra_body; none"
    )
    sampling: VLMSamplingParams = VLMSamplingParams()
    snap_tolerance_frames: int = Field(3, ge=0, description="a boundary this close to a gripper event is snapped to it (0: off)")
    gripper: GripperEventsParams | None = Field(None, description="gripper signal for snapping (None: no snapping)")
    max_concurrency: int = Field(
        16, ge=1, le=1024,
        description="openai: requests in flight at once per worker process (episodes annotated side by side); transformers: one at a time",
    )
    timeout_s: float = Field(120.0, gt=0, description="one request's limit on one server; then it moves to the next")
    max_retries: int = Field(3, ge=0, description="retries of a request after 429/5xx/timeouts/connection errors, each on the next server, with backoff")
    device: Literal["auto", "cpu", "cuda"] = "auto"

    @model_validator(mode="before")
    @classmethod
    def _old_names(cls, data: Any) -> Any:
        if isinstance(data, dict) and "concurrency" in data:  # the name before max_concurrency
            data = dict(data)
            old = data.pop("concurrency")
            data.setdefault("max_concurrency", old)
        return data

    @model_validator(mode="after")
    def _backend_needs(self) -> "VLMAnnotatorParams":
        if self.backend == "openai" and not self.base_url and self.spawn is None:
            raise ValueError("backend 'openai' needs `base_url` (e.g. http://127.0.0.1:8000/v1) or `spawn` (servers focal-prep starts)")
        if self.spawn is not None and self.base_url:
            raise ValueError("`spawn` starts the servers and knows their URLs: leave `base_url` out")
        if self.spawn is not None and self.backend != "openai":
            raise ValueError("`spawn` starts OpenAI-compatible servers: it needs backend 'openai'")
        if isinstance(self.base_url, list) and (not self.base_url or len(set(self.base_url)) != len(self.base_url)):
            raise ValueError("base_url: a list of distinct server URLs (at least one)")
        if self.api_key_env is not None and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.api_key_env):
            raise ValueError("api_key_env is the NAME of an environment variable (letters, digits, _), never the key itself")
        return self

    @property
    def base_urls(self) -> list[str]:
        """The servers requests go to, in round-robin order (spawned: 127.0.0.1:port+i)."""
        if self.spawn is not None:
            return [f"http://127.0.0.1:{self.spawn.port + i}/v1" for i in range(self.spawn.count)]
        if not self.base_url:
            return []
        return [self.base_url] if isinstance(self.base_url, str) else list(self.base_url)

    def unit_concurrency(self) -> int:
        """Annotate units one worker process runs at once (threads; the engine honours it): a
        served model answers many requests at once, an in-process model one at a time."""
        return self.max_concurrency if self.backend == "openai" else 1
# --- end vlm annotator -------------------------------------------------------------------


VLM_BACKEND_MODULES = {"openai": ("openai",), "transformers": ("transformers",)}

def _on_gpu(p: Any) -> float:
    """A model-backed backend's default GPU request: one, unless its `device` is cpu."""
    return 0 if getattr(p, "device", "auto") == "cpu" else 1


def _vlm_resources(p: "VLMAnnotatorParams") -> dict[str, Any]:
    if p.backend == "transformers":  # the model runs in the worker
        return {"gpus": _on_gpu(p), "memory_gb": 16}
    return {"gpus": 0, "memory_gb": 1}  # a client of a model server: I/O-bound (unit_concurrency)


ANNOTATORS = Registry("annotator", "annotator", {
    "manual": Backend(ManualAnnotatorParams, "focal_prep.annotators.manual:ManualAnnotator"),
    "gripper-events": Backend(GripperEventsAnnotatorParams, "focal_prep.annotators.gripper_events:GripperEventsAnnotator"),
    "vlm": Backend(VLMAnnotatorParams, "focal_prep.annotators.vlm:VLMAnnotator", extra="vlm", needs=lambda p: VLM_BACKEND_MODULES[p.backend],
                   libraries=lambda p: ("pillow", "cv2") + (("transformers", "torch") if p.backend == "transformers" else ()),
                   resources=_vlm_resources, decodes=True),
    "sim-events": Backend(SimEventsAnnotatorParams, "focal_prep.annotators.sim_events:SimEventsAnnotator", extra="replay", needs=("mujoco", "h5py"),
                          libraries=("mujoco", "h5py")),
}, default="manual", legacy_blocks={"manual": "manual", "gripper_events": "gripper-events", "vlm": "vlm"})
AnnotateParams = ANNOTATORS.field_type()


# --- mask sources: `stages.masks: {source: NAME, <its fields>, near_full_fraction: ...}` ------


class MasksCommon(ComponentParams):
    discriminator: ClassVar[str] = "source"

    source: str = Field(description="the backend (one of its registry's names)")
    near_full_fraction: float = Field(0.9, gt=0, le=1, description="QA flag for masks covering more of the image (open-vocabulary sources also flag their tracks with it).")


class NoMaskParams(MasksCommon):
    """No masks: only full-scope targets are valid."""

    source: Literal["none"] = "none"


class SimMaskParams(MasksCommon):
    source: Literal["sim"] = "sim"
    sidecar: Path = Field(description="Lossless mask sidecar (.npz per episode) written by the demo generator.")


# --- replay mask source (issue 16): simulator states + MJCF -> element segmentation -> entities
class ReplayAlignmentParams(Strict):
    view: str | None = Field(None, description="View whose RGB is re-rendered and compared (default: the first camera).")
    offset: int = Field(0, description="Known shift: dataset frame t shows state t + offset. A measured shift other than this refuses the episode.")
    max_offset: int = Field(2, ge=1, description="Shifts searched: offset - max_offset .. offset + max_offset.")
    frames: int = Field(8, ge=3, description="Dataset frames sampled (spread over the episode, where the state moves most); each is rendered at every searched shift.")
    shadows: bool = Field(False, description="Draw shadows in the compared renders (with a software renderer the shadow pass is most of the cost; structure barely depends on it).")
    max_distance: float = Field(0.25, gt=0, le=2, description=(
        "Refuse an episode whose median structure distance (1 - correlation of the image gradients) at the offset is larger: "
        "wrong model, camera, orientation or episode. A renderer, lighting or codec change stays well below (docs/replay.md)."))
    min_sharpness: float = Field(0.5, description=(
        "Refuse an episode whose optimum over shifts is flatter: the stored frames must be clearly closer to the render of their own "
        "state than to the neighbouring states' (about 1 when right, about 0 for a wrong episode)."))
    max_mean_abs_diff: float | None = Field(None, gt=0, description=(
        "Optional colour check: refuse a mean |render - frame| (0..255) above this. Off by default: a renderer version or lighting "
        "change moves colours (LIBERO-Object: about 36 between MuJoCo 2.3.7 and 3.3.7) without moving any mask."))
    enabled: bool = True


class ReplayMaskParams(MasksCommon):
    source: Literal["replay"] = "replay"
    format: Literal["robomimic-hdf5", "robocasa-extras"] = Field(description="Layout of the recorded states (docs/replay.md).")
    path: Path = Field(description="robomimic-hdf5: an HDF5 file or a folder of them (LIBERO: one per task); robocasa-extras: the folder holding extras/.")
    cameras: dict[str, str] = Field(description="Dataset view -> MuJoCo camera name.")
    orientation: Literal["none", "flipud", "rot180"] = Field("flipud", description="How MuJoCo's bottom-up render relates to the dataset's images.")
    entities: dict[str, list[str]] = Field(default_factory=dict, description=(
        "Overrides: entity -> body-name prefixes. An entity not listed is its instance name (body '<name>' or '<name>_*', "
        "else the body holding site '<name>', e.g. a LIBERO drawer region). Each matched body counts with its subtree; "
        "the most specific match wins."))
    asset_paths: list[str] = Field(default_factory=list, description="Folders searched for meshes/textures the XML names; 'package:NAME/sub' is inside an installed package.")
    geom_groups: list[int] = Field([1, 2], description="MuJoCo geom groups drawn (robosuite, LIBERO, RoboCasa: visual meshes, not group 0 collision geoms).")
    kinematics: Literal["state", "previous-substep", "auto"] = Field("state", description=(
        "'state': render the recorded state (images regenerated from states: LIBERO's own datasets); 'previous-substep': the pose "
        "robosuite drew a live observation with (it renders after mj_step without mj_forward, one physics substep behind the "
        "recorded qpos: robosuite's data collection, OpenVLA's LIBERO regeneration and so openpi's LIBERO); 'auto': per episode "
        "the one whose renders are closer to the sampled frames (both are measured and reported either way)."))
    episode_map: Literal["index", "actions"] = Field("index", description=(
        "'index': episode i replays the i-th raw episode (checked against the actions when both sides have them); "
        "'actions': matched by action hash."))
    actions_key: str = Field("actions", description="The dataset's action column matched against the raw actions.")
    match_threshold: float = Field(1e-4, ge=0, description="Nearest-match limit on the mean |action difference|.")
    alignment: ReplayAlignmentParams = ReplayAlignmentParams()


# --- open-vocabulary mask sources (issue 14: focal_prep/masks/grounded_sam2.py, sam3.py) ---
class GroundedSam2Params(MasksCommon):
    source: Literal["grounded-sam2"] = "grounded-sam2"
    detector: Path = Field(description="GroundingDINO from_pretrained folder (GroundingDinoForObjectDetection + processor).")
    segmenter: Path = Field(description="SAM 2 video from_pretrained folder (Sam2VideoModel + Sam2VideoProcessor).")
    box_threshold: float = Field(0.35, ge=0, le=1)
    text_threshold: float = Field(0.25, ge=0, le=1)
    keyframe_interval: int = Field(15, ge=1, description="Re-detect every N frames; also the SAM 2 window length (bounds memory).")
    min_iou: float = Field(0.3, gt=0, le=1, description="Box IoU for a detection to continue a visible track.")
    label_weight: float = Field(0.5, ge=0)
    min_label_similarity: float = Field(0.5, gt=0, le=1, description="Label/phrase word overlap for re-acquiring a lost track.")
    low_score: float = Field(0.4, ge=0, le=1, description="QA flag for matched detections scoring below this.")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["float32", "bfloat16", "float16"] = Field("float32", description="SAM 2 dtype (bfloat16 halves its memory on GPU).")


class Sam3Params(MasksCommon):
    source: Literal["sam3"] = "sam3"
    model: Path = Field(description="SAM 3 video from_pretrained folder (Sam3VideoModel + Sam3VideoProcessor).")
    score_threshold: float = Field(0.5, ge=0, le=1, description="Objects scoring below this on a frame are dropped there.")
    window_frames: int = Field(64, ge=2, description="Frames per SAM 3 session (bounds memory); windows share one frame.")
    low_score: float = Field(0.4, ge=0, le=1)
    device: Literal["auto", "cpu", "cuda"] = "auto"
# --- end of open-vocabulary mask sources ---


MASK_SOURCES = Registry("mask source", "source", {
    "none": Backend(NoMaskParams, "focal_prep.masks.none:NoMaskSource"),
    "sim": Backend(SimMaskParams, "focal_prep.masks.sim:SimSidecarSource"),
    "replay": Backend(ReplayMaskParams, "focal_prep.masks.replay:ReplaySource", extra="replay", needs=("mujoco", "h5py"),
                      libraries=("mujoco", "h5py"), resources={"memory_gb": 4}, decodes=True),  # decodes: the alignment check
    "grounded-sam2": Backend(GroundedSam2Params, "focal_prep.masks.grounded_sam2:GroundedSam2Source", extra="segment", needs=("transformers", "scipy"),
                             libraries=("transformers", "torch", "scipy"), resources=lambda p: {"gpus": _on_gpu(p), "memory_gb": 8}, decodes=True),
    "sam3": Backend(Sam3Params, "focal_prep.masks.sam3:Sam3Source", extra="segment", needs=("transformers",),
                    libraries=("transformers", "torch", "scipy"), resources=lambda p: {"gpus": _on_gpu(p), "memory_gb": 8}, decodes=True),
}, default="sim", legacy_blocks={"sim": "sim", "replay": "replay", "grounded_sam2": "grounded-sam2", "sam3": "sam3"})
MasksParams = MASK_SOURCES.field_type()


class AuditParams(Strict):
    rows: list[tuple[int, int]] = Field(
        default_factory=list, description="(episode_index, frame_index) rows whose dense features are dumped."
    )


# --- teachers: `stages.geometry.teacher: {kind: NAME, <its fields>}`, likewise motion ------------


class GeometryTeacherCommon(ComponentParams):
    discriminator: ClassVar[str] = "kind"
    runs_on: ClassVar[str] = "gpu"  # "cpu" for the CPU stand-ins (`focal-prep plan` says so)

    kind: str = Field(description="the backend (one of its registry's names)")
    mode: Literal["crop", "pad"] = "crop"
    batch_frames: int = Field(8, ge=1)
    prepare_workers: int = Field(2, ge=0, description=(
        "Threads decoding the views and preparing batches ahead of the model (0: in the unit's thread). How, not what: "
        "in no fingerprint (the same bytes with any number)."))


class PatchStatsTeacherParams(GeometryTeacherCommon):
    runs_on: ClassVar[str] = "cpu"

    kind: Literal["patch-stats-reference"] = "patch-stats-reference"
    seed: int = Field(0, description="Projection seed of the reference teacher.")


class VGGTTeacherParams(GeometryTeacherCommon):
    """focal_prep/teachers/vggt.py"""

    kind: Literal["vggt"] = "vggt"
    checkpoint: Path = Field(description="Local VGGT weights (model.pt or a from_pretrained folder of facebook/VGGT-1B).")
    dtype: Literal["auto", "bf16", "fp16", "fp32"] = Field("auto", description="Autocast precision; auto: bf16 (fp16 below compute capability 8), fp32 on CPU.")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    resize: Literal["pil", "torch"] = Field("pil", description=(
        "Where VGGT's bicubic resize runs. pil: PIL on the prepare threads (VGGT's own code); torch: PIL's filter in "
        "fixed point on the model's device (the GPU), uint8 frames copied to it; equal to PIL by test. In the identity."))


VGGT_HINT = ("`vggt` itself is on no package index: install it from its git source, "
             "`pip install git+https://github.com/facebookresearch/vggt` (or `pip install -e <your vggt checkout>`); see README 'Real teachers'")

GEOMETRY_TEACHERS = Registry("geometry teacher", "kind", {
    "patch-stats-reference": Backend(PatchStatsTeacherParams, "focal_prep.teachers.reference:PatchStatsGeometryTeacher",
                                     libraries=("pillow", "cv2")),
    "vggt": Backend(VGGTTeacherParams, "focal_prep.teachers.vggt:VGGTGeometryTeacher", extra="vggt", needs=("vggt", "einops", "safetensors"), hint=VGGT_HINT,
                    libraries=("torch", "pillow", "cv2"), resources=lambda p: {"gpus": _on_gpu(p), "cpus": 2, "memory_gb": 8}),
}, default="patch-stats-reference")
GeometryTeacherParams = GEOMETRY_TEACHERS.field_type()


class GeometryParams(Strict):
    teacher: GeometryTeacherParams = PatchStatsTeacherParams()
    audit: AuditParams = AuditParams()


class MotionTeacherCommon(ComponentParams):
    discriminator: ClassVar[str] = "kind"
    runs_on: ClassVar[str] = "gpu"

    kind: str = Field(description="the backend (one of its registry's names)")
    prepare_workers: int = Field(2, ge=0, description="Threads preparing clips ahead of the model (0: in the unit's thread); in no fingerprint.")


class DISFlowTeacherParams(MotionTeacherCommon):
    runs_on: ClassVar[str] = "cpu"

    kind: Literal["dis-flow-reference"] = "dis-flow-reference"
    flow_size: int = Field(630, ge=45, le=630, description="Side at which DIS flow is computed.")
    seed: int = 0


class Track4WorldTeacherParams(MotionTeacherCommon):
    """focal_prep/teachers/track4world.py (local paths; see README 'Real teachers')"""

    kind: Literal["track4world"] = "track4world"
    repo: Path = Field(description="Local checkout of TencentARC/Track4World (imported from, never modified).")
    checkpoint: Path = Field(description="The local track4world_da3.pth.")
    da3_snapshot: Path = Field(description="Local snapshot folder of depth-anything/DA3-GIANT-1.1.")
    dtype: Literal["auto", "fp16", "fp32"] = Field("auto", description="auto: fp16 autocast on CUDA (as upstream), fp32 on CPU.")
    device: Literal["auto", "cpu", "cuda"] = "auto"
    convnext_weights: Path | None = Field(None, description=(
        "Local torchvision convnext_tiny weights (convnext_tiny-983f1562.pth) for the context encoder, used only when the "
        "checkpoint lacks ctx_encoder.* (upstream downloads them; we never do). Not in the identity: the context encoder "
        "does not feed flow_aggregator3d, whose output is the target."))


MOTION_TEACHERS = Registry("motion teacher", "kind", {
    "dis-flow-reference": Backend(DISFlowTeacherParams, "focal_prep.teachers.reference:DISFlowMotionTeacher",
                                  libraries=("cv2", "pillow"), resources={"cpus": 2}),
    "track4world": Backend(Track4WorldTeacherParams, "focal_prep.teachers.track4world:Track4WorldMotionTeacher",
                           libraries=("torch", "cv2"), resources=lambda p: {"gpus": _on_gpu(p), "cpus": 2, "memory_gb": 16}),
}, default="dis-flow-reference")
MotionTeacherParams = MOTION_TEACHERS.field_type()


class MotionParams(Strict):
    teacher: MotionTeacherParams = DISFlowTeacherParams()
    audit: AuditParams = AuditParams()


class StatsParams(Strict):
    std_floor: float = Field(1e-6, gt=0)


class ReleaseParams(Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    version: str = Field(pattern=r"^[0-9A-Za-z][0-9A-Za-z._-]*$")
    shard_rows: int = Field(65536, ge=1, description="Rows per numeric shard.")


# --- qc stage (issue 29): measurements per episode, flags, camera calibration (docs/qc.md) ------------
class QcIdleParams(Strict):
    """Idle (no-op) frames and when an episode counts as idle."""

    mode: Literal["command", "target"] = Field("command", description=(
        "command: actions are velocity / delta commands (robosuite, LIBERO): idle when the motion dims' norm is below threshold "
        "and the gripper dims repeat the previous frame's (openvla's no-op rule); target: absolute targets (joint positions, "
        "next_state): idle when the action moved less than threshold since the previous frame"))
    motion_dims: list[int] | None = Field(None, description="command: action dims of the arm's motion (default: all but gripper_dims)")
    gripper_dims: list[int] = Field(default_factory=lambda: [-1], description="command: action dims of the gripper")
    threshold: float = Field(1e-4, ge=0, description="norm below which the arm does not move")
    min_frames: int = Field(1, ge=1, description="shorter idle runs are not idle")
    max_seconds: float = Field(2.0, gt=0, description="flag `idle`: an idle run at least this long ...")
    max_fraction: float = Field(0.5, gt=0, le=1, description="... or at least this fraction of the episode idle")


class QcFrameParams(Strict):
    check: bool = Field(True, description="decode every frame of the views and measure duplicated, frozen and black frames")
    views: list[str] | None = Field(None, description="views measured (default: the run's geometry and motion views)")
    max_diff: float = Field(0.1, ge=0, description="a frame whose mean |diff| (0..255) to the previous one is at most this is a duplicate")
    frozen_min_seconds: float = Field(0.5, gt=0, description="flag `frozen:<view>`: duplicates in a row while the robot is not idle, at least this long")
    max_duplicated_fraction: float = Field(0.25, ge=0, le=1, description="flag `duplicated:<view>`: more of the non-idle frames are duplicates")
    black_max_mean: float = Field(10.0, ge=0, description="flag `black:<view>`: a frame whose mean level (0..255) is at most this")


class QcTimingParams(Strict):
    max_gap_factor: float = Field(2.0, gt=1, description="flag `timestamp_gap`: a step of the acquisition clock longer than this many 1/fps")
    max_jitter_factor: float = Field(0.25, gt=0, description="flag `timestamp_jitter`: std of (step - 1/fps) above this many 1/fps")


class QcJumpParams(Strict):
    factor: float = Field(8.0, gt=1, description="a jump: the step changes by more than this many times the dimension's 90th-percentile step in one frame")
    flag: list[Literal["state", "action"]] = Field(default_factory=lambda: ["state"], description=(
        "signals whose jumps are flagged (`state_jump`, `action_jump`); scripted experts switch commands abruptly, so action "
        "jumps are recorded but not flagged by default"))


class QcReplayParams(Strict):
    max_mean_abs_diff: float = Field(8.0, gt=0, description="flag `replay_drift`: a replayed frame differs from the recorded one by more (0..255)")


class QcCalibrationParams(Strict):
    """Where camera intrinsics and extrinsics come from. Unset fields come from a `replay` mask
    source, a `sim-events` annotator (the raw states) and a `sim` sidecar's meta.json (the MuJoCo
    camera and orientation of each view)."""

    source: Literal["auto", "mujoco", "camera-info", "none"] = Field("auto", description=(
        "auto: mujoco when recorded states are configured (here, a replay mask source or a sim-events annotator), else "
        "camera-info when the dataset has meta/camera_info.json (focal-prep convert), else none"))
    format: Literal["robomimic-hdf5", "robocasa-extras"] | None = Field(None, description="mujoco: layout of the recorded states (docs/replay.md)")
    path: Path | None = Field(None, description="mujoco: the HDF5 file or the folder holding extras/")
    asset_paths: list[str] | None = Field(None, description="mujoco: folders searched for meshes the XML names ('package:NAME/sub')")
    cameras: dict[str, str] | None = Field(None, description="mujoco: dataset view -> MuJoCo camera")
    orientation: Literal["none", "flipud", "rot180"] | None = Field(None, description="mujoco: how the render relates to the dataset's images (default flipud)")
    kinematics: Literal["state", "previous-substep"] | None = Field(None, description="mujoco: the pose the observation was rendered with (as the replay source)")
    episode_map: Literal["index", "actions"] | None = Field(None, description="mujoco: how dataset episodes pair with raw ones (default index)")
    end_effector_site: str | None = Field(None, description="mujoco: the end-effector site (default: the first site named *grip_site)")


class QcParams(Strict):
    """The qc stage: measurements of every episode, with the thresholds that flag them."""

    action_key: str | None = Field(None, description="the action column (default: action or actions, whichever the dataset has)")
    state_key: str | None = Field(None, description="the state column (default: observation.state or state)")
    success_key: str | None = Field(None, description="a per-frame success column (default: next.success or success); an episode succeeded when any frame says so")
    idle: QcIdleParams = QcIdleParams()
    frames: QcFrameParams = QcFrameParams()
    timing: QcTimingParams = QcTimingParams()
    jumps: QcJumpParams = QcJumpParams()
    replay_drift: QcReplayParams = QcReplayParams()
    calibration: QcCalibrationParams = QcCalibrationParams()
# --- end qc stage ---------------------------------------------------------------------------------


class StagesConfig(Strict):
    ingest: IngestParams = IngestParams()
    annotate: AnnotateParams | None = None
    masks: MasksParams = NoMaskParams()
    geometry: GeometryParams = GeometryParams()
    motion: MotionParams = MotionParams()
    stats: StatsParams = StatsParams()
    qc: QcParams = QcParams()
    release: ReleaseParams | None = None


# Every component registry: validation messages drop their union tags from error locations.
COMPONENTS = (MASK_SOURCES, ANNOTATORS, GEOMETRY_TEACHERS, MOTION_TEACHERS)


class CostParams(Strict):
    """Per-unit times for ``focal-prep plan`` (planning only: in no fingerprint or manifest)."""

    geometry_s_per_frame: float | None = Field(None, gt=0, description="Seconds per frame (all geometry views); default: the VGGT H100 anchor.")
    motion_s_per_clip: float | None = Field(None, gt=0, description="Seconds per motion clip; default: the Track4World estimate.")
    device: Literal["gpu", "cpu"] = "gpu"
    atoms_per_view: float = Field(4.0, gt=0, description="Assumed distinct entity sets per view per frame, for the cache size.")


# ----------------------------------------------------------------------------- executor


class ExecutorConfig(Strict):
    """How units run; never part of a fingerprint or a release (the same bytes either way)."""

    kind: Literal["local", "ray"] = Field("local", description="local: this machine (`--workers`); ray: a Ray cluster (the `ray` extra)")
    address: str = Field(
        "auto",
        pattern=r"^(auto|local|ray://.+|[^\s:/]+:\d+)$",
        description="ray: 'auto' (the cluster this machine joined with `ray start`), 'ray://host:port' (Ray Client), 'host:port' (GCS), 'local' (start a one-machine Ray)",
    )
    pool_size: int | None = Field(None, ge=1, description="ray: actors per model-backed stage (default: as many as the cluster's resources hold)")
    max_retries: int = Field(2, ge=0, description="extra attempts for a unit that failed for a transient reason (out of memory, a model server that did not answer, a dead worker), with exponential backoff")
    lease_ttl_s: float = Field(300.0, gt=0, description="how long another host waits before it takes over this run's claims once its heartbeat stops (a crashed head node)")


class RunConfig(FileConfig):
    dataset: DatasetConfig
    tasks: Path | None = Field(None, description="Task manifest: subtask descriptions and entities per task.")
    views: ViewsConfig
    # strict: YAML's `yes`/`true` is a bool, and pydantic would otherwise read it as 1
    horizon: Annotated[int, Field(ge=1, strict=True, description="Action horizon H in frames.")] = 10
    clip_frames: Annotated[int, Field(ge=1, strict=True, description="K future frames per motion clip.")] = 10
    output_root: Path = Field(description="Where caches and releases are written.")
    split: SplitConfig = SplitConfig()
    on_bad_episode: Literal["fail", "exclude"] = Field(
        "fail", description="'exclude' drops an unusable episode, records why, and reports it."
    )
    stages: StagesConfig = StagesConfig()
    cost: CostParams = Field(CostParams(), exclude=True, description="focal-prep plan's per-unit times (not provenance)")
    executor: ExecutorConfig = Field(ExecutorConfig(), exclude=True)  # how, not what: kept out of resolved() and fingerprints

    @model_validator(mode="after")
    def _clip_within_horizon(self) -> "RunConfig":
        if self.clip_frames > self.horizon:
            raise ValueError(f"clip_frames ({self.clip_frames}) is more than horizon ({self.horizon}): the clip's frames t + round(k*H/K) "
                             f"would repeat frames; use clip_frames <= horizon")
        return self

    def resolved(self) -> dict[str, Any]:
        """The fully resolved configuration as plain JSON (what a release records)."""
        return self.model_dump(mode="json", exclude={"source_path"})


# ----------------------------------------------------------------------------- task manifest


# `starts_when` events of the sim-events annotator (focal_prep/annotators/sim_events.py, docs/annotations.md)
EVENT_ARITY = {"grasp": 1, "release": 1, "approach": 1, "open": 1, "close": 1, "on": 2, "in": 2}
_EVENT_RE = re.compile(r"^\s*([a-z]+)\s*\(\s*([^()]*?)\s*\)\s*$")


def parse_event(text: str) -> tuple[str, tuple[str, ...]]:
    """``"on(red_cube, green_cube)"`` -> ``("on", ("red_cube", "green_cube"))``; a ValueError
    says what is wrong (unknown kind, wrong number of arguments)."""
    m = _EVENT_RE.match(text)
    if not m:
        raise ValueError(f"{text!r} is not an event like grasp(red_cube) or on(red_cube, green_cube)")
    kind, args = m.group(1), tuple(a.strip() for a in m.group(2).split(",")) if m.group(2).strip() else ()
    if kind not in EVENT_ARITY:
        raise ValueError(f"{text!r}: unknown event {kind!r} (one of: {', '.join(sorted(EVENT_ARITY))})")
    if len(args) != EVENT_ARITY[kind] or not all(args):
        raise ValueError(f"{text!r}: {kind} takes {EVENT_ARITY[kind]} entit{'y' if EVENT_ARITY[kind] == 1 else 'ies'}")
    return kind, args


class SubtaskSpec(Strict):
    description: str = Field(min_length=1, description="Manual description; the language-loss target, verbatim.")
    entities: list[str] = Field(min_length=1)
    # left out of dumps when unset, so manifests (and their hashes in fingerprints) without it stay as they were
    starts_when: str | None = Field(None, exclude_if=lambda v: v is None, description=(
        "sim-events: the simulator event that starts this subtask, e.g. grasp(red_cube), release(x), approach(x), "
        "on(a, b), in(a, b), open(x), close(x)"))

    @field_validator("starts_when")
    @classmethod
    def _event(cls, v: str | None) -> str | None:
        if v is not None:
            parse_event(v)
        return v


class TaskSpec(Strict):
    task: str = Field(description="Task text exactly as the dataset stores it.")
    entities: list[str] = Field(min_length=1, description="Every entity of the task (never robot or gripper).")
    subtasks: list[SubtaskSpec] = Field(min_length=1)
    phrases: dict[str, str] = Field(
        default_factory=dict,
        description="entity -> detection phrase for open-vocabulary mask sources (default: the entity name, see `phrase`)",
    )
    # left out of dumps when unset, so manifests (and their hashes in fingerprints) without it stay as they were
    success_when: list[str] | None = Field(None, exclude_if=lambda v: v is None, description=(
        "qc: relations that hold on the last frame of a successful episode, judged by the sim-events rules on the recorded "
        "states, e.g. [on(red_cube, green_cube)]; LIBERO's BDDL goal predicates"))

    def phrase(self, entity: str) -> str:
        """The detection phrase of an entity: the manifest's, else the name with its instance
        suffix dropped and underscores as spaces (``akita_black_bowl_1`` -> "akita black bowl")."""
        if entity in self.phrases:
            return self.phrases[entity]
        import re

        return re.sub(r"_\d+$", "", entity).replace("_", " ")

    @model_validator(mode="after")
    def _entities_known(self) -> "TaskSpec":
        known = set(self.entities)
        for i, st in enumerate(self.subtasks):
            unknown = [e for e in st.entities if e not in known]
            if unknown:
                raise ValueError(f"subtasks[{i}] names entities {unknown} that the task does not list {sorted(known)}")
            if st.starts_when is not None:
                if i == 0:
                    raise ValueError("subtasks[0].starts_when: the first subtask starts at frame 0; an event can start only a later one")
                unknown = [e for e in parse_event(st.starts_when)[1] if e not in known]
                if unknown:
                    raise ValueError(f"subtasks[{i}].starts_when names entities {unknown} that the task does not list {sorted(known)}")
        for i, cond in enumerate(self.success_when or []):
            kind, args = parse_event(cond)
            if kind not in ("on", "in", "open", "close"):
                raise ValueError(f"success_when[{i}] {cond!r}: a success condition is a relation that holds at the end (on, in, open, close), not the event {kind!r}")
            unknown = [e for e in args if e not in known]
            if unknown:
                raise ValueError(f"success_when[{i}] names entities {unknown} that the task does not list {sorted(known)}")
        stray = sorted(set(self.phrases) - known)
        if stray:
            raise ValueError(f"phrases name entities {stray} that the task does not list {sorted(known)}")
        return self


class TaskManifest(Strict):
    tasks: list[TaskSpec]

    def for_task(self, text: str) -> TaskSpec | None:
        index = self.__dict__.get("_index")
        if index is None:  # built once (the model is frozen): planning asks once per episode
            index = {}
            for t in self.tasks:
                index.setdefault(t.task, t)
            self.__dict__["_index"] = index
        return index.get(text)


# ----------------------------------------------------------------------------- MCAP conversion


class StaticTransform(Strict):
    """A fixed camera pose: base_from_camera, as a ROS static transform gives it."""

    frame: str = Field("base", description="the parent frame (the robot's base)")
    translation: tuple[float, float, float] = Field(description="metres")
    rotation_xyzw: tuple[float, float, float, float] = Field(description="unit quaternion, ROS order (x, y, z, w)")


class CameraTopic(Strict):
    topic: str = Field(description="sensor_msgs/CompressedImage or Image, or foxglove.CompressedImage or RawImage")
    info_topic: str | None = Field(None, description="sensor_msgs/CameraInfo or foxglove.CameraCalibration")
    extrinsics: StaticTransform | None = Field(None, description="the camera's pose in the robot's base frame (its optical frame: x right, y down, z forward)")


class JointsSignal(Strict):
    topic: str = Field(description="sensor_msgs/JointState")
    joints: list[str] = Field(min_length=1, description="joint names, in the order they form the vector")
    field: Literal["position", "velocity", "effort"] = "position"


class ActionsSource(Strict):
    source: Literal["next_state", "topic"] = Field(
        "next_state", description="next_state: action[t] = state[t+1] (the last frame repeats its own state)"
    )
    topic: JointsSignal | None = None

    @model_validator(mode="after")
    def _topic(self) -> "ActionsSource":
        if self.source == "topic" and self.topic is None:
            raise ValueError("source 'topic' needs `topic: {topic: ..., joints: [...]}`")
        return self


class McapConvertConfig(FileConfig):
    """``focal-prep convert mcap CONFIG``: MCAP (ROS 2 / Foxglove), ROS 1 bags, rosbag2 folders -> LeRobot v3.0."""

    recordings: Path = Field(description="An .mcap or .bag file or a rosbag2 folder (one episode each), or a folder of them.")
    output: Path = Field(description="LeRobot v3.0 dataset folder to write (rewritten when recordings change).")
    repo_id: str = "local/mcap"
    fps: int = Field(10, description="frame rate of the written dataset, a whole number of frames per second (LeRobot 0.6 stores an integer fps)")
    task: str | dict[str, str] = Field(description="Task text, or recording file stem -> task text.")
    cameras: dict[str, CameraTopic] = Field(min_length=1, description="view key -> topics (the first is the time reference)")
    state: JointsSignal
    gripper: JointsSignal | None = Field(None, description="appended to the state; held from the last value (discrete)")
    actions: ActionsSource = ActionsSource()
    clock: Literal["header", "log"] = Field("header", description="header stamp (log time where a stamp is zero) or log time")
    reference: str | None = Field(None, description="camera whose frames define the grid (default: the first)")
    max_staleness_s: float = Field(0.05, gt=0, description="a grid frame whose nearest sample is farther is dropped")
    max_gap_s: float = Field(1.0, gt=0, description="a jump of the reference clock beyond this (or backwards) flags the recording")
    max_dropped_fraction: float = Field(0.2, ge=0, le=1, description="more dropped frames than this flags the recording")
    max_camera_skew_s: float = Field(0.02, gt=0, description="frames whose cameras' acquisition times differ by more are flagged in the report")
    vcodec: str = Field("libsvtav1", description="video codec of the written dataset (lerobot's RGBEncoderConfig.vcodec, e.g. h264)")

    @field_validator("fps", mode="before")
    @classmethod
    def _fps(cls, v: Any) -> Any:
        """A rate LeRobot stores exactly, refused here (before any recording is read) otherwise.

        LeRobot 0.6 declares ``fps`` an integer: ``meta/info.json``, its video streams (time base
        1/fps, ``video.fps`` from the stream's integer rate) and its timestamps ``i / fps``. A
        fractional rate was rounded there (7.5 -> 8: a silent 6.7 % time warp); below 1 it fails
        after the whole recording has been decoded."""
        if isinstance(v, bool):
            raise ValueError(f"fps must be a number of frames per second, not {v}")
        if not isinstance(v, (int, float)):
            return v  # pydantic's own type error
        if not math.isfinite(v) or v < 1 or v != int(v):
            near = sorted({max(1, math.floor(v)), max(1, math.ceil(v))}) if math.isfinite(v) else [10]
            raise ValueError(f"fps {v} cannot be stored: LeRobot 0.6 datasets have an integer frame rate of at least 1 "
                             f"(meta/info.json fps, the video streams' rate, timestamps i/fps); use {' or '.join(map(str, near))}, "
                             f"or a rate your cameras divide evenly")
        return int(v)


def load_mcap_config(path: str | Path) -> McapConvertConfig:
    return _load_file_config(path, McapConvertConfig)


# ----------------------------------------------------------------------------- loading


def _error_loc(loc: tuple, raw: Any) -> tuple[list[str], tuple[Registry, str] | None]:
    """An error's location as the user wrote it, and the component backend it is inside:
    pydantic puts a discriminated union's tag into the location (``stages.masks.sim.sidecar``);
    the flat config has no such key, so a tag that is not a key of the input at that point is
    dropped (``stages.masks.sidecar``)."""
    out, node, inside = [], raw, None
    for part in loc:
        if isinstance(node, dict) and part not in node:
            reg = next((r for r in COMPONENTS if part in r.backends and node.get(r.discriminator, r.default) == part), None)
            if reg is not None:
                inside = (reg, part)
                continue
        out.append(str(part))
        if isinstance(node, dict):
            node = node.get(part)
        elif isinstance(node, list) and isinstance(part, int) and 0 <= part < len(node):
            node = node[part]
        else:
            node = None
    return out, inside


def _error_message(e: dict, loc: list[str], inside: tuple[Registry, str] | None) -> tuple[list[str], str]:
    if e["type"] == "extra_forbidden":
        if inside is None or len(e["loc"]) < 2:
            return loc, "unknown key"
        reg, name = inside
        key = e["loc"][-1]
        owners = [n for n in reg.names if key in reg[n].params.model_fields]
        return loc, f"unknown key for {reg.what} {name!r}" + (f" (a field of {', '.join(map(repr, owners))})" if owners else "")
    if e["type"] in ("union_tag_invalid", "union_tag_not_found"):
        ctx = e.get("ctx", {})
        disc, tags = ctx.get("discriminator", "").strip("'"), set(re.findall(r"'([^']*)'", str(ctx.get("expected_tags", ""))))
        reg = next((r for r in COMPONENTS if r.discriminator == disc and (not tags or tags == set(r.backends))), None)
        valid = ", ".join(reg.names) if reg else str(ctx.get("expected_tags", ""))
        what = reg.what if reg else "value"
        if e["type"] == "union_tag_not_found":
            return [*loc, disc], f"missing (one of: {valid})"
        return [*loc, disc], f"unknown {what} {e['ctx']['tag']!r} (one of: {valid})"
    return loc, e["msg"]


def _format_validation(path: Path, err: ValidationError, raw: Any = None) -> str:
    """One line per error: ``FILE: dotted.field: what is wrong`` (one error: one line)."""
    lines = []
    for e in err.errors():
        loc, msg = _error_message(e, *_error_loc(tuple(e["loc"]), raw))
        lines.append(f"{'.'.join(loc) or '(top level)'}: {msg}")
    if len(lines) == 1:
        return f"{path}: {lines[0]}"
    return "\n".join([f"{path}: invalid configuration ({len(lines)} errors)", *(f"  {x}" for x in lines)])


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, except that a key given twice is an error (PyYAML keeps the last)."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen: dict = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r} (first at line {seen[key]})", key_node.start_mark)
        seen[key] = key_node.start_mark.line + 1
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def _read_yaml(path: Path) -> Any:
    if not path.exists():
        raise ConfigError(f"{path}: file not found")
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder, not a YAML file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (not UTF-8)") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None


def _load_file_config(path: str | Path, model: type[FileConfig]):
    path = Path(path).resolve()
    raw = _read_yaml(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        cfg = model.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(_format_validation(path, e, raw)) from None
    return cfg.model_copy(update={"source_path": path})


def load_run_config(path: str | Path) -> RunConfig:
    return _load_file_config(path, RunConfig)


def load_task_manifest(path: str | Path) -> TaskManifest:
    path = Path(path)
    raw = _read_yaml(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a task manifest is a mapping with a `tasks:` list")
    try:
        return TaskManifest.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(_format_validation(path, e, raw)) from None
