#!/usr/bin/env bash
# Install with the test extra and run the whole test suite (a run that collects no test fails).
source "$(dirname "$0")/env.sh"
exec .venv/bin/python -m pytest -q "$@"
