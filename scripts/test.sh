#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite: unit, property, multi-process and fault tests.
# Two pytest workers (pytest-xdist), one test file each at a time: most of the multi-process
# tests wait on real time (a rover driving, a stack shutting down), so two files share the
# two cores well. LCNAV_TEST_WORKERS=0 runs everything in this one process.
set -euo pipefail
cd "$(dirname "$0")/.."
{ [ -x .venv/bin/lcnav ] && .venv/bin/python -c "import xdist" 2>/dev/null; } || ./scripts/setup.sh
exec .venv/bin/python -m pytest -q -p no:cacheprovider -n "${LCNAV_TEST_WORKERS:-2}" \
  --dist loadfile "$@"
