#!/usr/bin/env bash
# Regenerates the bundled sample logs (deterministic: same seed, same bytes).
# Usage: samples/regenerate.sh [LOCTOOL]   (`make samples` calls it)
set -euo pipefail
LOCTOOL=${1:-loctool}
cd "$(dirname "$0")"
"$LOCTOOL" simulate office -o office --force --seed 0 --format mcap \
  --set simulate.compression=zstd --set simulate.laser.beams=180 \
  --set simulate.laser.rate_hz=5 --set simulate.odometry_rate_hz=20 \
  --set simulate.ground_truth_rate_hz=20 --set simulate.imu.rate_hz=50
