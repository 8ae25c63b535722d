#!/usr/bin/env bash
# Create .venv and install lcnav with its test tools. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[dev]'
# Compile the estimator's, the navigator's, the world's and the safety layer's kernels into
# numba's on-disk cache now (about 60 s, once per install) rather than in the first run that
# needs them.
.venv/bin/python -c "import lcnav_core.estimation, lcnav_core.navigator, lcnav_core.world_kernels"
