#!/usr/bin/env bash
# Install with the test extras (test, sim, replay, vlm, segment, vggt, ray, report, review) and run the whole test suite (a run that
# collects no test fails). Two system packages, installed with apt-get when this runs as root
# on Debian/Ubuntu and they are missing: OSMesa (libosmesa6) for the simulator test's headless
# rendering, and Chromium (chromium) for the review page's browser tests, which fail without it
# (FOCAL_PREP_NO_BROWSER=1 skips them, knowingly; CI never sets it).
export FOCAL_PREP_EXTRAS=${FOCAL_PREP_EXTRAS:-test,sim,replay,vlm,segment,vggt,ray,report,review}
apt_missing=()
ldconfig -p 2>/dev/null | grep -q libOSMesa || apt_missing+=(libosmesa6)
[ -x "${FOCAL_PREP_CHROMIUM:-/usr/bin/chromium}" ] || [ "${FOCAL_PREP_NO_BROWSER:-0}" = 1 ] || apt_missing+=(chromium fonts-liberation)
if [ ${#apt_missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${apt_missing[@]}" >/dev/null
  else
    echo "warning: missing system packages ${apt_missing[*]} (Debian/Ubuntu: apt-get install ${apt_missing[*]}): the simulator test needs libosmesa6, the review page's browser tests chromium" >&2
  fi
fi
source "$(dirname "$0")/env.sh"
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
exec .venv/bin/python -m pytest -q "$@"
