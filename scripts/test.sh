#!/usr/bin/env bash
# Install with the test extras (test, sim, replay, vlm, segment, vggt, ray, report) and run the whole test suite (a run that collects no
# test fails). The simulator test renders headless with OSMesa (Debian: libosmesa6), which
# this script installs with apt-get when it runs as root and the library is missing.
export FOCAL_PREP_EXTRAS=${FOCAL_PREP_EXTRAS:-test,sim,replay,vlm,segment,vggt,ray,report}
if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
  else
    echo "warning: libOSMesa not found; install it (Debian/Ubuntu: apt-get install libosmesa6) for the simulator test" >&2
  fi
fi
source "$(dirname "$0")/env.sh"
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
exec .venv/bin/python -m pytest -q "$@"
