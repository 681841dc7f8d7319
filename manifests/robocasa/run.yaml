# Run-config template for RoboCasa Atomic-24 (Human-50: 50 human demonstrations per task) as
# RoboCasa's LeRobot conversion stores it: three cameras, the task text being each episode's
# `ep_meta["lang"]` (the sampled object is part of it). Make the concrete task manifest first:
#   focal-prep manifest instantiate manifests/robocasa/atomic24_tasks.yaml --dataset <dataset.root> -o robocasa_tasks.yaml
#   focal-prep manifest check robocasa_tasks.yaml --dataset <dataset.root>
# Paths are relative to this file. Reference: README.md "Configuration" and "Task manifests".
dataset:
  root: ../../data/robocasa/atomic24_human50      # edit
  repo_id: robocasa/atomic24_human50
tasks: ../../out/robocasa/robocasa_tasks.yaml     # the instantiated manifest (see above)
views:
  # left agent view first (VGGT's reference frame), then the right agent view and the wrist camera
  geometry: [observation.images.robot0_agentview_left, observation.images.robot0_agentview_right, observation.images.robot0_eye_in_hand]
  motion: observation.images.robot0_agentview_left
horizon: 50                         # H: RoboCasa policies predict 50-step chunks (and execute 25)
clip_frames: 10                     # K: the current frame and ten future frames over the 50-step chunk
output_root: ../../out/robocasa
on_bad_episode: exclude
stages:
  annotate:
    annotator: gripper-events       # until the VLM annotator exists; set state_key/gripper_dims to the dataset's gripper joints
    state_key: observation.state
    gripper_dims: [-2, -1]
    reduce: spread
  masks:
    source: none                    # RoboCasa masks come from replaying the states in `extras/` in the simulator
  geometry:
    teacher: {kind: patch-stats-reference, mode: crop}
  motion:
    teacher: {kind: dis-flow-reference}
  release:
    name: robocasa-atomic24
    version: "1"
