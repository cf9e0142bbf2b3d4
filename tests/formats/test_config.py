"""Strict configuration loading: unknown keys, types, ranges, overrides, defaults files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from loctool.formats.config import build, load_config, parse_override, render_yaml
from loctool.pipeline.errors import ConfigError
from loctool.pipeline.schema import to_plain
from loctool.pipeline.stages import SECTIONS, STAGES, SimulateStage

REPO = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_nested_unknown_key_names_path_and_suggestion(tmp_path):
    f = write(tmp_path, "my.yaml", "simulate:\n  laser:\n    sigmma: 0.02\n")
    with pytest.raises(ConfigError, match=r"unknown key `simulate\.laser\.sigmma` in .*my\.yaml; "
                                          r"did you mean `sigma`\?"):
        load_config(SimulateStage, [f])


def test_unknown_top_level_key(tmp_path):
    f = write(tmp_path, "a.yaml", "simulat: {}\n")
    with pytest.raises(ConfigError, match="unknown key `simulat`.*did you mean `simulate`"):
        load_config(SimulateStage, [f])


@pytest.mark.parametrize("text, match", [
    ("simulate:\n  laser:\n    beams: 3.5\n", r"`simulate\.laser\.beams` .* must be an integer"),
    ("simulate:\n  laser:\n    beams: true\n", r"must be an integer, got True"),
    ("simulate:\n  laser:\n    sigma: fast\n", r"`simulate\.laser\.sigma` .* must be a number"),
    ("simulate:\n  laser:\n    sigma: -0.1\n", r"must be >= 0.0, got -0.1"),
    ("simulate:\n  laser:\n    dropout: 1.5\n", r"must be <= 1.0"),
    ("robot:\n  wheelbase: 0\n", r"`robot\.wheelbase` .* must be > 0.0"),
    ("simulate:\n  laser: 3\n", r"`simulate\.laser` .* must be a mapping"),
    ("simulate:\n  laser:\n    sigma: .nan\n", r"must be finite"),
])
def test_wrong_type_and_range_rejected(tmp_path, text, match):
    f = write(tmp_path, "bad.yaml", text)
    with pytest.raises(ConfigError, match=match):
        load_config(SimulateStage, [f])


def test_a_damping_factor_of_1_is_refused(tmp_path):
    """lambda_factor 1 would leave the damping where it is after a rejected step, and the
    optimiser would try the same step for ever: the config refuses it."""
    from loctool.pipeline.stages import OptimizeStage

    f = write(tmp_path, "o.yaml", "optimize:\n  lambda_factor: 1.0\n")
    with pytest.raises(ConfigError, match=r"`optimize\.lambda_factor` .* must be > 1\.0"):
        load_config(OptimizeStage, [f])
    assert load_config(OptimizeStage, [], ["optimize.lambda_factor=1.5"]).optimize.lambda_factor \
        == 1.5


def test_literal_choice_suggests(tmp_path):
    from loctool.pipeline.stages import IngestStage
    f = write(tmp_path, "i.yaml", "ingest:\n  time_source: heder\n")
    with pytest.raises(ConfigError, match="one of 'header', 'log'.*did you mean `header`"):
        load_config(IngestStage, [f])


def test_later_files_and_overrides_win(tmp_path):
    a = write(tmp_path, "a.yaml", "simulate:\n  laser:\n    sigma: 0.02\n    beams: 100\n")
    b = write(tmp_path, "b.yaml", "simulate:\n  laser:\n    sigma: 0.03\n")
    cfg = load_config(SimulateStage, [a, b], ["simulate.laser.beams=200", "robot.wheelbase=0.5"])
    assert cfg.simulate.laser.sigma == 0.03
    assert cfg.simulate.laser.beams == 200
    assert cfg.robot.wheelbase == 0.5
    assert cfg.simulate.imu == SimulateStage().simulate.imu  # untouched sections keep defaults


def test_override_typed_by_schema():
    with pytest.raises(ConfigError, match=r"--set simulate.laser.beams=many.*must be an integer"):
        load_config(SimulateStage, [], ["simulate.laser.beams=many"])
    with pytest.raises(ConfigError, match="unknown key `simulate.lazer`.*`laser`"):
        load_config(SimulateStage, [], ["simulate.lazer.beams=3"])
    with pytest.raises(ConfigError, match="must look like key.path=value"):
        parse_override("simulate.laser.beams")


def test_configs_are_frozen():
    cfg = SimulateStage()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.simulate.laser.beams = 3  # type: ignore[misc]


def test_missing_and_invalid_yaml_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(SimulateStage, [tmp_path / "nope.yaml"])
    f = write(tmp_path, "broken.yaml", "simulate: [1, 2\n")
    with pytest.raises(ConfigError, match="broken.yaml line .* not valid YAML"):
        load_config(SimulateStage, [f])


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_rendered_defaults_round_trip(stage):
    cls = STAGES[stage]
    text = render_yaml(cls())
    assert "#" in text
    assert build(cls, yaml.safe_load(text)) == cls()


@pytest.mark.parametrize("name", sorted(SECTIONS))
def test_shipped_config_files_equal_the_defaults(name):
    """configs/<section>.yaml is what people copy: it must say what the code does."""
    path = REPO / "configs" / f"{name}.yaml"
    data = yaml.safe_load(path.read_text())
    assert list(data) == [name]
    built = build(SECTIONS[name], data[name], name, str(path))
    assert to_plain(built) == to_plain(SECTIONS[name]())


def test_configs_ship_as_package_data():
    from importlib.resources import files
    assert files("loctool.configs").joinpath("robot.yaml").is_file()


def test_exponent_without_dot_is_a_number(tmp_path):
    """YAML 1.1 reads 1e-7 as a string; a float key takes it as the number it means."""
    f = write(tmp_path, "k.yaml", "robot:\n  k_r: 1e-7\n")
    cfg = load_config(SimulateStage, [f], ["simulate.errors.k_l=2e-7"])
    assert cfg.robot.k_r == 1e-7 and cfg.simulate.errors.k_l == 2e-7
    with pytest.raises(ConfigError, match="must be a number"):
        load_config(SimulateStage, [], ["simulate.errors.k_l=1e-7x"])


def test_a_profile_may_carry_other_stages_sections(tmp_path):
    """A robot profile with its laser's `lines` settings loads for a stage without a
    `lines` section (odometry): those are checked by their own class, not used; a typo in
    them, or a section no stage has, is still refused."""
    from loctool.pipeline.stages import OdometryStage

    prof = tmp_path / "profile.yaml"
    prof.write_text("robot:\n  wheelbase: 0.4\nlines:\n  wall_sigma: 0.02\n")
    assert load_config(OdometryStage, [prof], shared=SECTIONS).robot.wheelbase == 0.4
    with pytest.raises(ConfigError, match="unknown key `lines`"):
        load_config(OdometryStage, [prof])
    prof.write_text("robot:\n  wheelbase: 0.4\nlines:\n  wall_sigmma: 0.02\n")
    with pytest.raises(ConfigError, match="unknown key `lines.wall_sigmma`"):
        load_config(OdometryStage, [prof], shared=SECTIONS)
    prof.write_text("robot:\n  wheelbase: 0.4\nline:\n  wall_sigma: 0.02\n")
    with pytest.raises(ConfigError, match="unknown key `line`"):
        load_config(OdometryStage, [prof], shared=SECTIONS)
