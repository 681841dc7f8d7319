# The embedded robosuite demo annotated by `sim-events` from its recorded simulator states (raw/demo.hdf5):
# contacts, poses and joints -> grasp/release/on/... -> subtask starts (docs/annotations.md). Needs the replay
# extra, and the sim extra for the demo's meshes (package:robosuite/models/assets).
# Paths are relative to this file. Reference: README.md "Configuration".
dataset:
  root: ../../demo/robosuite/dataset
  repo_id: focal-prep/robosuite-demo
tasks: robosuite_tasks.yaml
views:
  geometry: [image, wrist_image]   # VGGT order: the first view (agentview) is its reference frame
  motion: image                    # the agent view
horizon: 10                        # H: action chunk length in frames (LIBERO-like)
clip_frames: 10                    # K: future frames per motion clip
output_root: ../../out/demo
split:
  default: train
  assign: {val: [3]}
stages:
  annotate:
    annotator: sim-events
    format: robomimic-hdf5
    path: ../../demo/robosuite/raw/demo.hdf5
    entities: {red_cube: [cubeA_], green_cube: [cubeB_], blue_cube: [cubeC_]}
    asset_paths: ["package:robosuite/models/assets"]
  masks:
    source: sim
    sidecar: ../../demo/robosuite/sidecar
  geometry:
    teacher: {kind: patch-stats-reference, mode: crop}
    audit: {rows: [[0, 30]]}
  motion:
    teacher: {kind: dis-flow-reference, flow_size: 210}
    audit: {rows: [[0, 30]]}
  release:
    name: robosuite-demo
    version: "1"
