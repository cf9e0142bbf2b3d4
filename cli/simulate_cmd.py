"""`loctool simulate SCENARIO -o OUT`."""

from __future__ import annotations

from pathlib import Path

import click

from loctool.formats.config import nested_settings
from loctool.formats.logwriter import LOG_NAMES, LogFormat
from loctool.formats.worldio import (
    load_scenario,
    scenario_files,
    write_simulated_run,
    write_world,
)
from loctool.pipeline.simulate import (
    run_rng,
    scenario_plans,
    simulate_run,
    simulated_run,
    simulation_result,
)
from loctool.pipeline.stages import SimulateStage

from .common import progress, resolve_config, run_folder, stage_options, write


@click.command()
@click.argument("scenario")
@click.option("--format", "fmt", type=click.Choice(["mcap", "ros1", "ros2", "ros2-mcap"]),
              default="mcap", show_default=True,
              help="Log format of each run (ros2: rosbag2 sqlite3; ros2-mcap: rosbag2 mcap).")
@stage_options
def simulate(scenario: str, fmt: LogFormat, configs: tuple[Path, ...], overrides: tuple[str, ...],
             out: Path, seed: int, force: bool) -> None:
    """Simulate SCENARIO (square-path, office, kidnap, corridor, parallel, lidar3d, a
    generated floor plan family:SEED or family:SEED:KIND, or a scenario YAML) into OUT.

    A generated floor plan (KIND rooms, corridors, hall, ring or symmetric) brings its own
    robot and laser settings, below those of --config and --set.
    OUT gets world.yaml and run_000/, run_001/, … each with its log and truth.yaml.
    """
    sc = load_scenario(scenario)
    cfg = resolve_config(SimulateStage, configs, overrides, base=nested_settings(sc.overrides))
    plans = scenario_plans(sc, cfg.simulate.runs)
    inputs = scenario_files(scenario)
    with run_folder(out, "simulate", cfg, inputs=inputs, seed=seed, force=force) as rf:
        write_world(rf.path("world.yaml"), sc.world)
        truths = []
        with progress("simulating", len(plans)) as bar:
            for i, plan in enumerate(plans):
                rng = run_rng(seed, i)
                physics = simulate_run(sc.world, plan, cfg.simulate, cfg.robot, rng,
                                       progress=progress)
                run = simulated_run(sc, i, plan, physics, cfg.simulate, cfg.robot, rng,
                                    seed=seed, fmt=fmt, log_name=LOG_NAMES[fmt])
                write_simulated_run(rf.path(f"run_{i:03d}"), fmt, run, cfg.robot,
                                    cfg.simulate.compression)
                truths.append(run.truth)
                bar(1)
        write(rf, simulation_result(sc, truths, fmt))
