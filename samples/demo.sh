#!/usr/bin/env bash
# The main job on the bundled sample (called by `make demo`): LOCTOOL BIN, OUTPUT FOLDER.
set -euo pipefail
LOCTOOL=${1:-loctool}
OUT=${2:-demo_out}
SAMPLE=samples/office/run_000/log.mcap
mkdir -p "$OUT"
echo "== loctool info $SAMPLE"
"$LOCTOOL" info "$SAMPLE"
echo
echo "== loctool ingest $SAMPLE -o $OUT/ingest"
"$LOCTOOL" ingest "$SAMPLE" -o "$OUT/ingest" --force
echo
echo "== loctool odometry $SAMPLE -o $OUT/odometry (wheel encoders, chapter's error model)"
"$LOCTOOL" odometry "$SAMPLE" -o "$OUT/odometry" --force
echo
echo "== loctool lines $SAMPLE -o $OUT/lines"
"$LOCTOOL" lines "$SAMPLE" -o "$OUT/lines" --force
echo
echo "== loctool build-map $SAMPLE --type lines -o $OUT/map_lines (from the ground-truth poses)"
"$LOCTOOL" build-map "$SAMPLE" --type lines -o "$OUT/map_lines" --force
echo
echo "== loctool localize samples/office/run_001/log.mcap --method ekf --map $OUT/map_lines/map_lines.yaml -o $OUT/localize_ekf"
"$LOCTOOL" localize samples/office/run_001/log.mcap --method ekf \
  --map "$OUT/map_lines/map_lines.yaml" -o "$OUT/localize_ekf" --force
echo
echo "== loctool simulate square-path -o $OUT/square (Borenstein's square, E_d=1.004, E_b=1.012)"
"$LOCTOOL" simulate square-path -o "$OUT/square" --force \
  --set simulate.errors.E_d=1.004 --set simulate.errors.E_b=1.012 \
  --set simulate.errors.k_r=1e-7 --set simulate.errors.k_l=1e-7 \
  --set simulate.laser.beams=32 --set simulate.compression=zstd
echo
echo "== loctool calibrate square-path $OUT/square -o $OUT/calibration (UMBmark)"
"$LOCTOOL" calibrate square-path "$OUT/square" -o "$OUT/calibration" --force
echo
echo "outputs:"
echo "  $OUT/ingest/manifest.yaml      streams, counts, frames, static transforms, findings"
echo "  $OUT/ingest/*.npy              one memory-mappable array per stream column"
echo "  $OUT/odometry/                  trajectory.tum, covariances.npy, odometry.png, metrics.json"
echo "  $OUT/lines/lines.csv           line features (alpha, r, covariance, end points) of every scan"
echo "  $OUT/map_lines/map_lines.yaml  the line map with credibility (map_lines.png)"
echo "  $OUT/localize_ekf/            run 1 localized in run 0's line map: trajectory.tum, localize.png"
echo "  $OUT/square/run_*/log.mcap     10 square-path runs with ground truth"
echo "  $OUT/calibration/              calibration.yaml (apply with --config), square_path.png"
echo "  $OUT/*/run.yaml                command line, resolved config, inputs, versions"
