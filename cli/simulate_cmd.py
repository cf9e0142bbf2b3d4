"""`loctool simulate SCENARIO -o OUT`."""

from __future__ import annotations

import click
import numpy as np
import yaml
from loctool.formats.logwriter import LOG_NAMES, LogWriter
from loctool.formats.rosmsg import record_msg
from loctool.formats.worldio import load_scenario, write_world
from loctool.pipeline.schema import to_plain
from loctool.pipeline.simulate import sim_records, simulate_run, truth_summary
from loctool.pipeline.stages import SimulateStage
from loctool.pipeline.worlds import BUILTIN_SCENARIOS

from .common import echo, log, progress, resolve_config, run_folder, stage_options


@click.command()
@click.argument("scenario")
@click.option("--format", "fmt", type=click.Choice(["mcap", "ros1", "ros2", "ros2-mcap"]),
              default="mcap", show_default=True,
              help="Log format of each run (ros2: rosbag2 sqlite3; ros2-mcap: rosbag2 mcap).")
@stage_options
def simulate(scenario: str, fmt: str, configs, overrides, out, seed, force) -> None:
    """Simulate SCENARIO (square-path, office, kidnap, corridor, lidar3d, or a scenario YAML) into OUT.

    OUT gets world.yaml and run_000/, run_001/, … each with its log and truth.yaml.
    """
    cfg = resolve_config(SimulateStage, configs, overrides)
    sc = load_scenario(scenario)
    plans = list(sc.runs)
    if cfg.simulate.runs:
        plans = [plans[i % len(plans)] for i in range(cfg.simulate.runs)]
    inputs = [p for p in [scenario] if scenario not in BUILTIN_SCENARIOS]
    with run_folder(out, "simulate", cfg, inputs=inputs, seed=seed, force=force) as rf:
        write_world(rf.path("world.yaml"), sc.world)
        if sc.topology is not None:
            rf.path("topological.yaml").write_text(yaml.safe_dump(sc.topology, sort_keys=False))
        total_s = 0.0
        with progress("simulating", len(plans)) as bar:
            for i, plan in enumerate(plans):
                rng = np.random.default_rng([seed, i])
                run = simulate_run(sc.world, plan, cfg.simulate, cfg.robot, rng)
                folder = rf.path(f"run_{i:03d}")
                folder.mkdir()
                _write_log(folder / LOG_NAMES[fmt], fmt, run, cfg)
                truth = truth_summary(run, plan, cfg.simulate, cfg.robot, rng)
                truth.update(scenario=sc.name, run=i, seed=[seed, i], format=fmt,
                             log=LOG_NAMES[fmt], nominal_robot=to_plain(cfg.robot))
                (folder / "truth.yaml").write_text(yaml.safe_dump(truth, sort_keys=False))
                total_s += truth["duration_s"]
                log.info("run_%03d: %.1f s, %.1f m", i, truth["duration_s"], truth["distance_m"])
                bar(1)
        rf.metrics.update(runs=len(plans), simulated_time_s=round(total_s, 3), format=fmt)
    echo(f"simulated {len(plans)} run(s) of {sc.name} into {out}")


def _write_log(path, fmt, run, cfg) -> None:
    robot = cfg.robot
    with LogWriter(path, fmt, cfg.simulate.compression if fmt == "mcap" else "none") as w:
        ts = w.typestore
        for stamp, topic, rec, static in sim_records(run, cfg.simulate, robot):
            msg = record_msg(ts, rec, robot.left_wheel_joint, robot.right_wheel_joint)
            w.write(topic, stamp, msg, latching=static)
