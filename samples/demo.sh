#!/usr/bin/env bash
# The main job on the bundled sample (called by `make demo`): LOCTOOL BIN, OUTPUT FOLDER.
set -euo pipefail
LOCTOOL=${1:-loctool}
OUT=${2:-demo_out}
mkdir -p "$OUT"
echo "== simulating Borenstein's square path (5 CW + 5 CCW runs) into $OUT/square"
"$LOCTOOL" simulate square-path -o "$OUT/square" --force \
  --set simulate.errors.E_d=1.004 --set simulate.errors.E_b=1.012
echo
echo "outputs:"
echo "  $OUT/square/world.yaml           the world (wall segments)"
echo "  $OUT/square/run_*/log.mcap       one MCAP log per run (encoders, odometry, scans, IMU, tf, ground truth)"
echo "  $OUT/square/run_*/truth.yaml     true parameters and return-position errors of each run"
echo "  $OUT/square/run.yaml             command line, resolved config, inputs, versions"
