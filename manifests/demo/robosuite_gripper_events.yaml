# The embedded robosuite demo annotated by the gripper-events heuristic (model-free; scored against the
# scripted ground truth by `focal-prep eval annotations`, README "How right are the labels").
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
    annotator: gripper-events      # state dims 6, 7: the two finger positions (opposite signs)
    gripper_dims: [6, 7]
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
