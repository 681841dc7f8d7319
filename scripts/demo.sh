#!/usr/bin/env bash
# The embedded demo end to end: install, run every stage, verify the release, write a Rerun file.
source "$(dirname "$0")/env.sh"
.venv/bin/focal-prep run manifests/demo/synthetic.yaml
.venv/bin/focal-prep verify out/demo/releases/synthetic-demo/1 --config manifests/demo/synthetic.yaml
if .venv/bin/focal-prep inspect --help >/dev/null 2>&1; then
  .venv/bin/focal-prep inspect out/demo/releases/synthetic-demo/1 --config manifests/demo/synthetic.yaml --episode 0 --save out/demo/episode_0.rrd
fi
