#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite: unit, property, multi-process and fault tests.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/lcnav ] || ./scripts/setup.sh
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
