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
RUN1=samples/office/run_001/log.mcap
echo "== loctool build-map $SAMPLE -o $OUT/map_grid (SLAM: scan matching, loop closure; map frame anchored to the ground truth)"
"$LOCTOOL" build-map "$SAMPLE" -o "$OUT/map_grid" --force --set slam.anchor=ground_truth
echo
echo "== loctool build-map $SAMPLE --type lines --poses $OUT/map_grid/trajectory.tum -o $OUT/map_lines (line map from the SLAM poses)"
"$LOCTOOL" build-map "$SAMPLE" --type lines --poses "$OUT/map_grid/trajectory.tum" \
  -o "$OUT/map_lines" --force
echo
echo "== loctool localize $RUN1 --method ekf --map $OUT/map_lines/map_lines.yaml -o $OUT/localize_ekf"
"$LOCTOOL" localize "$RUN1" --method ekf --map "$OUT/map_lines/map_lines.yaml" \
  -o "$OUT/localize_ekf" --force
echo
echo "== loctool localize $RUN1 --method mcl --map $OUT/map_grid/map.yaml -o $OUT/localize_mcl (unknown start)"
"$LOCTOOL" localize "$RUN1" --method mcl --map "$OUT/map_grid/map.yaml" -o "$OUT/localize_mcl" --force
echo
for m in ekf mcl; do
  echo "== loctool evaluate $OUT/localize_$m/trajectory.tum --ref $RUN1 --ref-topic /ground_truth -o $OUT/evaluate_$m"
  "$LOCTOOL" evaluate "$OUT/localize_$m/trajectory.tum" --ref "$RUN1" --ref-topic /ground_truth \
    --max-diff 0.02 -o "$OUT/evaluate_$m" --force
done
echo
"$(dirname "$LOCTOOL")/python" - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
g = json.load(open(f"{out}/map_grid/metrics.json"))
print(f"map (run 0): {g['keyframes']} keyframes, {g['closures_accepted']} loop closures, "
      f"SLAM ATE {g['ate_rmse_m']:.3f} m (odometry alone {g['ate_rmse_odometry_m']:.3f} m)")
print(f"{'run 1 localized':<22} {'APE RMSE m':>11} {'APE max m':>10} {'RPE RMSE m':>11}")
for m, label in (("ekf", "EKF on the line map"), ("mcl", "MCL, unknown start")):
    e = json.load(open(f"{out}/evaluate_{m}/metrics.json"))
    a = e["ape_translation_m"]
    print(f"{label:<22} {a['rmse']:>11.3f} {a['max']:>10.3f} {e['rpe_translation_m']['rmse']:>11.4f}")
PY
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
echo "  $OUT/map_grid/                run 0 mapped by SLAM: map.pgm + map.yaml (ROS map_server), build_map.png, trajectory.tum"
echo "  $OUT/map_lines/map_lines.yaml  the line map from the SLAM poses, with credibility (map_lines.png)"
echo "  $OUT/localize_ekf/, localize_mcl/  run 1 localized in run 0's maps: trajectory.tum, localize.png"
echo "  $OUT/evaluate_ekf/, evaluate_mcl/  APE/RPE against run 1's ground truth: metrics.json, errors.csv, evaluate.png"
echo "  $OUT/square/run_*/log.mcap     10 square-path runs with ground truth"
echo "  $OUT/calibration/              calibration.yaml (apply with --config), square_path.png"
echo "  $OUT/*/run.yaml                command line, resolved config, inputs, versions"
