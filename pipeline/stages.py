"""The registry of stage configs: what `loctool config show STAGE` prints."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .beacons import BeaconConfig
from .calibration import CalibrateConfig
from .ekf import EkfConfig
from .evaluate import EvaluateConfig
from .ingest import IngestConfig
from .lidar3d import Lidar3dConfig
from .linemap import LineMapConfig
from .lines import LinesConfig
from .markov import GridMarkovConfig
from .mcl import MclConfig
from .methods import METHODS
from .odometry import OdometryConfig
from .posegraph import OptimizeConfig
from .register3d import RegisterConfig
from .robot import RobotProfile
from .schema import section
from .simulate import SimulateConfig
from .slam2d import SlamConfig
from .topological import TopoConfig


@dataclass(frozen=True)
class IngestStage:
    """`loctool info` and `loctool ingest`."""

    robot: RobotProfile = section(RobotProfile, "robot profile (configs/robot.yaml)")
    ingest: IngestConfig = section(IngestConfig, "reading logs")


@dataclass(frozen=True)
class SimulateStage:
    """`loctool simulate`."""

    robot: RobotProfile = section(RobotProfile, "nominal robot profile (what the robot believes)")
    simulate: SimulateConfig = section(SimulateConfig, "the simulated robot, sensors and errors")


@dataclass(frozen=True)
class OdometryStage:
    """`loctool odometry`."""

    robot: RobotProfile = section(RobotProfile, "robot profile (configs/robot.yaml)")
    ingest: IngestConfig = section(IngestConfig, "reading logs")
    odometry: OdometryConfig = section(OdometryConfig, "dead reckoning and its error model")


@dataclass(frozen=True)
class CalibrateStage:
    """`loctool calibrate square-path|odometry`."""

    robot: RobotProfile = section(RobotProfile, "nominal robot profile being calibrated")
    ingest: IngestConfig = section(IngestConfig, "reading logs")
    calibrate: CalibrateConfig = section(CalibrateConfig, "calibration settings")


@dataclass(frozen=True)
class LinesStage:
    """`loctool lines`."""

    robot: RobotProfile = section(RobotProfile, "robot profile (configs/robot.yaml)")
    ingest: IngestConfig = section(IngestConfig, "reading logs")
    lines: LinesConfig = section(LinesConfig, "line extraction")


@dataclass(frozen=True)
class BuildMapStage:
    """`loctool build-map`."""

    robot: RobotProfile = section(RobotProfile, "robot profile (configs/robot.yaml)")
    ingest: IngestConfig = section(IngestConfig, "reading logs")
    odometry: OdometryConfig = section(OdometryConfig, "the motion input (only "
                                       "`odometry.source` applies here)")
    lines: LinesConfig = section(LinesConfig, "line extraction")
    linemap: LineMapConfig = section(LineMapConfig, "line-map fusion and credibility")
    slam: SlamConfig = section(SlamConfig, "2D laser SLAM (--type grid)")
    lidar3d: Lidar3dConfig = section(Lidar3dConfig, "3D LiDAR SLAM (--lidar 3d)")


def _localize_stage() -> type:
    """`loctool localize`: the robot, reading logs, the motion input, and the config sections
    of every method in the registry (a new method brings its own)."""
    fields: list[tuple[str, type, Any]] = [
        ("robot", RobotProfile, section(RobotProfile, "robot profile (configs/robot.yaml)")),
        ("ingest", IngestConfig, section(IngestConfig, "reading logs")),
        ("odometry", OdometryConfig, section(OdometryConfig, "the motion input (only "
                                             "`odometry.source` applies here)"))]
    seen = {name for name, _, _ in fields}
    for method in METHODS.values():
        for name, cls, doc in method.sections:
            if name not in seen:
                seen.add(name)
                fields.append((name, cls, section(cls, doc)))
    cls = dataclasses.make_dataclass("LocalizeStage", fields, frozen=True)
    cls.__doc__ = "`loctool localize`."
    cls.__module__ = __name__
    return cls


LocalizeStage = _localize_stage()


@dataclass(frozen=True)
class OptimizeStage:
    """`loctool optimize`."""

    optimize: OptimizeConfig = section(OptimizeConfig, "pose-graph optimisation")


@dataclass(frozen=True)
class EvaluateStage:
    """`loctool evaluate`."""

    evaluate: EvaluateConfig = section(EvaluateConfig, "trajectory evaluation")


@dataclass(frozen=True)
class RegisterStage:
    """`loctool register`."""

    register: RegisterConfig = section(RegisterConfig, "two-cloud registration")


#: stage name -> its root config class
STAGES: dict[str, type] = {
    "ingest": IngestStage,
    "simulate": SimulateStage,
    "odometry": OdometryStage,
    "calibrate": CalibrateStage,
    "lines": LinesStage,
    "build-map": BuildMapStage,
    "localize": LocalizeStage,
    "optimize": OptimizeStage,
    "register": RegisterStage,
    "evaluate": EvaluateStage,
}

#: top-level section name -> its class (a file given to `config validate` without --stage)
SECTIONS: dict[str, type] = {
    "robot": RobotProfile,
    "ingest": IngestConfig,
    "simulate": SimulateConfig,
    "odometry": OdometryConfig,
    "calibrate": CalibrateConfig,
    "lines": LinesConfig,
    "linemap": LineMapConfig,
    "ekf": EkfConfig,
    "beacons": BeaconConfig,
    "grid": GridMarkovConfig,
    "mcl": MclConfig,
    "topological": TopoConfig,
    "optimize": OptimizeConfig,
    "slam": SlamConfig,
    "register": RegisterConfig,
    "lidar3d": Lidar3dConfig,
    "evaluate": EvaluateConfig,
}
