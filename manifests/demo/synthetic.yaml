# Run config of the embedded demo (demo/synthetic: a synthetic tabletop, not a simulator).
# Paths are relative to this file. Reference: README.md "Configuration".
dataset:
  root: ../../demo/synthetic/dataset
  repo_id: focal-prep/synthetic-demo
tasks: synthetic_tasks.yaml
views:
  geometry: [image, wrist_image]   # VGGT order: the first view is its reference frame
  motion: image                    # the agent view
horizon: 10                        # H: action chunk length in frames
clip_frames: 10                    # K: future frames per motion clip
output_root: ../../out/synthetic
split:
  default: train
  assign: {val: [3]}
stages:
  annotate:
    annotator: manual
    path: ../../demo/synthetic/ground_truth.json
    review: ../../out/synthetic/review.json   # decisions of `focal-prep review` (--serve: the review page); for a real
                                      # dataset keep it beside its config, under version control
  masks:
    source: sim
    sidecar: ../../demo/synthetic/sidecar
  geometry:
    teacher: {kind: patch-stats-reference, mode: crop}
    audit: {rows: [[0, 10]]}
  motion:
    teacher: {kind: dis-flow-reference, flow_size: 210}
    audit: {rows: [[0, 10]]}
  release:
    name: synthetic-demo
    version: "1"
