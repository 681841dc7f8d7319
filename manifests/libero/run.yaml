# Run-config template for openpi's LIBERO dataset (physical-intelligence/libero: LeRobot v2.0,
# one parquet per episode with `image` and `wrist_image` as embedded 256x256 PNG, state f32[8],
# actions f32[7], 10 fps; the 40 tasks of LIBERO-Spatial, -Object, -Goal and -10 in one dataset).
# Copy it, point dataset.root at your local copy, and check the tasks first:
#   focal-prep manifest check manifests/libero/libero_tasks.yaml --dataset <dataset.root>
# Paths are relative to this file. Reference: README.md "Configuration" and "Task manifests".
dataset:
  root: ../../data/physical-intelligence/libero   # edit: e.g. $HF_LEROBOT_HOME/physical-intelligence/libero
  repo_id: physical-intelligence/libero
  format: v2.0
tasks: libero_tasks.yaml            # all 40 tasks (per suite: libero_{spatial,object,goal,10}_tasks.yaml)
views:
  geometry: [image, wrist_image]    # agent view first: VGGT's reference frame
  motion: image                     # the agent view
horizon: 10                         # H: LIBERO policies predict and execute 10-step chunks
clip_frames: 10                     # K: future frames per motion clip
output_root: ../../out/libero
on_bad_episode: exclude
stages:
  annotate:
    annotator: gripper-events       # until the VLM annotator exists; LIBERO state[-2:] are the finger joints
    state_key: state
    gripper_dims: [-2, -1]
    reduce: spread
  masks:
    source: none                    # LIBERO datasets hold no masks: they come from replaying states in the simulator
  geometry:
    teacher: {kind: patch-stats-reference, mode: crop}   # `vggt` with a checkpoint once that backend is built
  motion:
    teacher: {kind: dis-flow-reference}                  # `track4world` likewise
  release:
    name: libero
    version: "1"
