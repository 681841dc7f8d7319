#!/usr/bin/env bash
# The embedded demo end to end: install, run every stage on the shipped robosuite demo,
# verify the release, audit two rows, and write a Rerun recording of episode 0. Installs the
# `review` extra, so that the review page works on the demo right after (the line it prints).
export FOCAL_PREP_EXTRAS=${FOCAL_PREP_EXTRAS:-review}
source "$(dirname "$0")/env.sh"
.venv/bin/focal-prep run manifests/demo/robosuite.yaml
.venv/bin/focal-prep verify out/demo/releases/robosuite-demo/1 --config manifests/demo/robosuite.yaml
.venv/bin/focal-prep audit out/demo/releases/robosuite-demo/1 manifests/demo/robosuite.yaml
.venv/bin/focal-prep inspect out/demo/releases/robosuite-demo/1 --config manifests/demo/robosuite.yaml --episode 0 --save out/demo/episode_0.rrd
echo "review the demo's annotations in the browser: .venv/bin/focal-prep review manifests/demo/robosuite.yaml --serve --ground-truth demo/robosuite/ground_truth.json"
