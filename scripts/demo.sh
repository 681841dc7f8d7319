#!/usr/bin/env bash
# The embedded demo end to end: install, run every stage on the shipped robosuite demo,
# verify the release, audit two rows, and write a Rerun recording of episode 0.
source "$(dirname "$0")/env.sh"
.venv/bin/focal-prep run manifests/demo/robosuite.yaml
.venv/bin/focal-prep verify out/demo/releases/robosuite-demo/1 --config manifests/demo/robosuite.yaml
.venv/bin/focal-prep audit out/demo/releases/robosuite-demo/1 manifests/demo/robosuite.yaml
.venv/bin/focal-prep inspect out/demo/releases/robosuite-demo/1 --config manifests/demo/robosuite.yaml --episode 0 --save out/demo/episode_0.rrd
