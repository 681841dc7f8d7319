# Run config of the embedded demo: robosuite (MuJoCo) scripted experts, demo/robosuite.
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
    annotator: manual              # the scripted phases' ground truth; try `gripper-events` too
    path: ../../demo/robosuite/ground_truth.json
    review: ../../out/demo/review.json   # decisions of `focal-prep review` (--serve: the review page); for a real
                                      # dataset keep it beside its config, under version control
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
