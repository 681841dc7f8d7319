# The embedded robosuite demo with masks re-rendered from its recorded states (mask source `replay`)
# instead of the shipped sidecar; everything else as in robosuite.yaml. Needs the replay extra.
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
output_root: ../../out/demo-replay
split:
  default: train
  assign: {val: [3]}
stages:
  annotate:
    annotator: manual              # the scripted phases' ground truth; try `gripper-events` too
    path: ../../demo/robosuite/ground_truth.json
  masks:
    source: replay
    format: robomimic-hdf5
    path: ../../demo/robosuite/raw/demo.hdf5
    cameras: {image: agentview, wrist_image: robot0_eye_in_hand}
    orientation: flipud           # MuJoCo renders bottom-up, the dataset stores top-down
    entities: {red_cube: [cubeA_], green_cube: [cubeB_], blue_cube: [cubeC_]}
    asset_paths: ["package:robosuite/models/assets"]
    episode_map: index
    kinematics: previous-substep  # robosuite drew each observation one physics substep behind the recorded state
    alignment: {view: image, max_offset: 2}
  geometry:
    teacher: {kind: patch-stats-reference, mode: crop}
    audit: {rows: [[0, 30]]}
  motion:
    teacher: {kind: dis-flow-reference, flow_size: 210}
    audit: {rows: [[0, 30]]}
  release:
    name: robosuite-demo
    version: "1"
