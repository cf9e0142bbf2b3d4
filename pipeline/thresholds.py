"""Batch thresholds (pure): the metrics each command reports, the manifest's rules checked
when it is loaded, and a run's metrics judged against them."""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError

# Every run folder's metrics.json (formats/runfolder.py), whatever the command; result_mcap
# with --mcap.
_EVERY_RUN = {"schema_version", "stage", "wall_time_s", "result_mcap"}
# pipeline.metrics.localization_metrics
_LOCALIZATION = {"ate_rmse_m", "matched_poses", "nees_mean", "nees_share_inside_95"}

# The top-level keys of each command's metrics.json, read from the StageResult each runner
# builds. tests/test_batch.py checks that
# the cheap stages write no key missing here.
METRICS: dict[str, frozenset[str]] = {k: frozenset(v | _EVERY_RUN) for k, v in {
    # pipeline.odometry.odometry; compare_with_truth
    "odometry": {"mode", "source", "poses", "path_length_m", "final_position_m",
                 "matched_poses", "ground_truth_length_m", "final_position_error_m",
                 "drift_percent", "ate_aligned_rmse_m", "ate_start_aligned_rmse_m",
                 "nees_mean", "nees_share_inside_95", "nees_bounds_95"},
    # pipeline.features.extract_lines
    "lines": {"extractor", "scans", "lines", "lines_per_scan", "lines_per_scan_max",
              "time_per_scan_ms", "scans_per_second"},
    # pipeline.mapping: build_line_map; build_grid_map with pipeline.slam2d's map_quality
    # and slam_truth_metrics (2D); build_lidar_map with slam3d_truth_metrics (3D)
    "build-map": {"type", "poses", "scans", "scans_used", "lines_observed", "features",
                  "features_dropped", "mean_credibility",
                  "keyframes", "front_end_failures", "uncertainty_scale", "closures_accepted",
                  "closures_rejected", "final_graph_error", "time_s", "scans_per_second",
                  "map", "map_frame", "endpoint_to_wall_mean_m", "endpoint_to_wall_median_m",
                  "occupied_near_endpoint_share", "wall_thickness_m", "ate_rmse_m",
                  "ate_rmse_odometry_m", "ate_rmse_front_end_keyframes_m",
                  "frames", "deskew", "voxel_size_m", "odometry_fps", "closures_by_descriptor",
                  "map_points", "ate_rmse_anchored_m", "ate_rmse_anchored_odometry_m",
                  "loop_drift_before_m", "loop_drift_after_m"},
    # pipeline.methods: ekf, triangulation; grid and mcl with pipeline.metrics.filter_metrics
    # and pipeline.mapfit.fit_metrics (ekf: map_fit_median, map_fit_low_share)
    # (cells_*, particles_*); topological with pipeline.topological.node_accuracy
    "localize": _LOCALIZATION | {
        "method", "scans", "updates", "match_rate", "rejected_matches", "nis_mean_normalised",
        "nis_share_inside_95", "lost_intervals_ns", "steps_per_second",
        "fixes", "fix_rate", "detections", "beacons_in_map", "ate_rmse_fixes_m",
        "converged_at_s", "converged_after_m", "converged_share", "recoveries",
        "recovery_stamps_ns", "cells_per_update_mean", "cells_per_update_max",
        "particles_per_update_mean", "particles_per_update_max", "updates_per_second",
        "within_20cm_5deg_at_s", "within_20cm_5deg_after_m", "error_share_over_0.5m",
        "converged_at_end", "false_convergence_share", "map_fit_median",
        "map_fit_converged_median", "map_fit_low_share", "localized", "localized_reason",
        "events", "nodes", "final_node", "final_belief", "correct_share_after_3",
        "correct_share", "events_at_a_node"},
    # pipeline.optimization.optimize_graph
    "optimize": {"dimension", "poses", "edges", "initial_error", "start_error", "final_error",
                 "iterations", "converged", "time_s", "initialization", "not_psd_edges",
                 "error_history"},
    # pipeline.evaluate.evaluate
    "evaluate": {"relations", "estimate", "reference", "associated", "align", "scale",
                 "ape_translation_m", "ape_rotation_deg", "rpe_delta", "rpe_delta_unit",
                 "rpe_translation_m", "rpe_rotation_deg", "ate_rmse_m", "consistency",
                 "kitti_drift"},
    # pipeline.register3d.register_clouds
    "register": {"fitness", "inlier_rmse_m", "correspondences", "levels", "time_s",
                 "T_target_source", "source_points", "target_points"},
    # pipeline.simulate.simulation_result
    "simulate": {"runs", "simulated_time_s", "format"},
    # formats.dataset.IngestResult.stage_result (ingest)
    "ingest": {"streams", "selected", "findings", "skipped_messages", "undecodable_messages"},
}.items()}

_BOUNDS = ("min", "max")
# YAML 1.1 reads 1e-3 (no dot) as a string; formats/config.py accepts it the same way
_FLOAT_LITERAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


@dataclass(frozen=True)
class Rule:
    """One gate: the metric's value must lie within [min, max] (either bound optional)."""

    min: float | None = None
    max: float | None = None


Rules = dict[str | None, dict[str, Rule]]   # scope (a command; None: every job) → metric → rule


def reported_key(name: str, keys: frozenset[str]) -> str | None:
    """The top-level metrics.json key a (dotted) metric name reads: its longest dotted
    prefix in ``keys`` (``ape_translation_m.rmse`` → ``ape_translation_m``), else None."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in keys:
            return ".".join(parts[:i])
    return None


def _bound(value: Any, where: str) -> float:
    if isinstance(value, str) and _FLOAT_LITERAL.fullmatch(value.strip()):
        value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r} (a gate at "
                          f"{value!r} never fails or always does)")
    return float(value)


def parse_rule(value: Any, where: str) -> Rule:
    """One threshold ``{min: X, max: Y}`` (either bound optional), checked."""
    if not isinstance(value, Mapping) or not value:
        raise ConfigError(f"{where}: give {{min: X}} and/or {{max: Y}}, got {value!r}")
    unknown = sorted(str(k) for k in value if k not in _BOUNDS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; a threshold has min and/or max")
    rule = Rule(**{k: _bound(value[k], f"{where}.{k}") for k in _BOUNDS if k in value})
    if rule.min is not None and rule.max is not None and rule.min > rule.max:
        raise ConfigError(f"{where}: min {rule.min:g} > max {rule.max:g}, so no value can "
                          "pass; swap them")
    return rule


def _is_scope(key: Any, value: Any) -> bool:
    """A command's name holding metric rules (not a rule on a metric of that name, such as
    lines' own `lines` count: a rule's values are numbers, a scope's are mappings)."""
    return key in METRICS and isinstance(value, Mapping) and \
        any(isinstance(v, Mapping) for v in value.values())


def _metric_rules(doc: Mapping, where: str, command: str | None) -> dict[str, Rule]:
    rules = {}
    for name, value in doc.items():
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}: metric name {name!r} must be a non-empty string")
        at = f"{where}.{name}"
        if command is not None and reported_key(name, METRICS[command]) is None:
            raise ConfigError(f"{at}: {command} never reports {name}{_suggest(name, command)}")
        rules[name] = parse_rule(value, at)
    return rules


def parse_thresholds(doc: Any, where: str, own_command: str | None = None) -> Rules:
    """The ``thresholds`` mapping at ``where`` (the top level, or a job's with its own
    command, the only scope a job may use): ``{scope: {metric: Rule}}``, checked."""
    if doc is None:
        return {}
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{where} must be a mapping of metric: {{min: X, max: Y}}, "
                          f"got {doc!r}")
    out: Rules = {None: {}}
    for key, value in doc.items():
        if not _is_scope(key, value):
            out[None].update(_metric_rules({key: value}, where, None))
            continue
        if own_command is not None and key != own_command:
            raise ConfigError(f"{where}.{key}: this job runs {own_command}; scope a job's "
                              f"thresholds to {own_command} or put them in the top-level "
                              "thresholds")
        out[key] = _metric_rules(value, f"{where}.{key}", key)
    return out


def _suggest(name: str, command: str) -> str:
    close = difflib.get_close_matches(name, sorted(METRICS[command]), n=2)
    return f" (did you mean {' or '.join(close)}?)" if close else \
        f" (its metrics: {', '.join(sorted(METRICS[command] - _EVERY_RUN))})"


def check_unscoped(rules: Rules, command: str, where: str, job: str) -> None:
    """Every unscoped metric must be one the job's command reports (exit 2 otherwise)."""
    for name in rules.get(None, {}):
        if reported_key(name, METRICS[command]) is not None:
            continue
        cmds = [c for c, keys in METRICS.items() if reported_key(name, keys) is not None]
        every = sorted(set().union(*METRICS.values()))
        close = difflib.get_close_matches(name, every, n=2)
        fix = (f"scope it to the commands that report it: thresholds: {{{cmds[0]}: "
               f"{{{name}: ...}}}} ({', '.join(cmds)})" if cmds else
               "no command reports it" + (f"; did you mean {' or '.join(close)}?" if close
                                          else ": check the spelling"))
        raise ConfigError(f"{where}.{name}: job {job!r} runs {command}, which never reports "
                          f"{name}; {fix}")


def rules_for(command: str, top: Rules, own: Rules) -> dict[str, Rule]:
    """A job's rules: the top level's, then its command's scope, then the job's own (the
    later win)."""
    return {**top.get(None, {}), **top.get(command, {}), **own.get(None, {}),
            **own.get(command, {})}


def lookup(metrics: Mapping[str, Any], name: str) -> tuple[bool, Any]:
    """(present, value) of a (dotted) metric name in a metrics.json mapping; a null value is
    present. A key that holds dots itself (``error_share_over_0.5m``) wins over reading
    into a mapping."""
    if name in metrics:
        return True, metrics[name]
    parts = name.split(".")
    for i in range(len(parts) - 1, 0, -1):
        head = ".".join(parts[:i])
        if isinstance(metrics.get(head), Mapping):
            return lookup(metrics[head], ".".join(parts[i:]))
    return False, None


def _miss(name: str, value: Any, found: bool, rule: Rule) -> str | None:
    if not found:
        return f"{name} is not in metrics.json"
    if value is None:
        return f"{name} is null in metrics.json (not available in this run)"
    if isinstance(value, Mapping):
        return (f"{name} is a group in metrics.json, not a number; gate one of its keys: "
                + ", ".join(f"{name}.{k}" for k in list(value)[:4]))
    if not isinstance(value, (int, float)):
        return f"{name} is {value!r} in metrics.json, not a number"
    if math.isnan(value):
        return f"{name} is NaN"
    if rule.max is not None and value > rule.max:
        return f"{name} {value:.4g} > max {rule.max:g}"
    if rule.min is not None and value < rule.min:
        return f"{name} {value:.4g} < min {rule.min:g}"
    return None


def judge(job: Mapping[str, Any], code: int, error: str, seconds: float, folder: str,
          metrics: Mapping[str, Any] | None, rules: Mapping[str, Rule], resumed: bool) -> dict:
    """One report row: a failed job (nonzero exit, or no metrics of its own: ``error``
    says why), or its metrics judged against its rules (missed, passed or resumed)."""
    row: dict[str, Any] = {
        "name": job["name"], "log": str(job["log"]), "command": job["command"],
        "exit_code": code, "error": error or None, "seconds": seconds, "metrics": {},
        "misses": [], "folder": folder}
    if code != 0 or metrics is None:
        row["status"] = "failed"
        return row
    for name, rule in rules.items():
        found, value = lookup(metrics, name)
        row["metrics"][name] = value
        miss = _miss(name, value, found, rule)
        if miss:
            row["misses"].append(miss)
    row["status"] = "missed" if row["misses"] else ("resumed" if resumed else "passed")
    return row
