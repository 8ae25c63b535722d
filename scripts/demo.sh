#!/usr/bin/env bash
# Set up (if needed) and run the main job: the multi-process stack on the default scenario.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/lcnav ] || ./scripts/setup.sh
exec .venv/bin/lcnav up default --out runs/default "$@"
