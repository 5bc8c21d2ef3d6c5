"""Configuration: TOML round trips, unknown keys, and one clear error per invalid field."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, stats

from rhcast import ConfigError
from rhcast.sim import ChannelConfig, ForestConfig, RobotConfig, TreeRadius, WorldConfig


def test_defaults_round_trip_through_toml(tmp_path):
    cfg = WorldConfig()
    path = tmp_path / "world.toml"
    path.write_text(cfg.to_toml())
    assert WorldConfig.from_toml(path) == cfg


@pytest.mark.parametrize("radius", [
    0.35,
    {"dist": "uniform", "low": 0.2, "high": 0.6},
    {"dist": "lognormal", "median": 0.3, "sigma": 0.4},
    {"dist": "lognormal", "median": 0.3, "sigma": 0.4, "max": 0.9},
])
def test_every_section_round_trips(radius):
    cfg = WorldConfig.from_dict({
        "physics_hz": 100.0, "substeps": 2, "source": 3,
        "forest": {"width": 80.0, "height": 30.5, "density": 0.125, "radius": radius},
        "robots": {"count": 4, "radius": 0.2, "max_speed": 1.5, "max_accel": 0.75, "placement": "points",
                   "points": [[1.0, 1.0], [2.0, 1.0], [3.0, 1.0], [4.0, 1.5]], "clearance": 0.0,
                   "avoidance_range": 0.0, "robot_avoidance_range": 0.25, "control_hz": 20.0},
        "channel": {"range": 12.5, "beta_model": "exponential", "beta": 3.0, "decay_length": 7.0,
                    "planning_range": 15.0},
    })
    again = WorldConfig.from_toml_str(cfg.to_toml())
    assert again == cfg
    assert again.to_dict() == cfg.to_dict()


def test_a_fixed_radius_is_written_as_a_number():
    assert "radius = 0.3\n" in WorldConfig().to_toml()
    assert WorldConfig.from_dict({"forest": {"radius": {"dist": "fixed", "value": 0.3}}}) == WorldConfig()


def test_models_are_frozen():
    cfg = WorldConfig()
    with pytest.raises(Exception):
        cfg.physics_hz = 10.0  # type: ignore[misc]
    with pytest.raises(Exception):
        cfg.robots.count = 3  # type: ignore[misc]


@pytest.mark.parametrize("data, key, allowed", [
    ({"physics": 50.0}, "physics:", "physics_hz"),
    ({"robots": {"cuont": 3}}, "robots.cuont", "count"),
    ({"forest": {"radius": {"dist": "uniform", "low": 0.1, "high": 0.2, "mode": 1.0}}}, "forest.radius.mode", "high"),
    ({"channel": {"Range": 3.0}}, "channel.Range", "range"),
])
def test_unknown_key_is_an_error_naming_it(data, key, allowed):
    with pytest.raises(ConfigError) as exc:
        WorldConfig.from_dict(data)
    msg = str(exc.value)
    assert key in msg and "unknown key" in msg and allowed in msg


@pytest.mark.parametrize("data, field, hint", [
    ({"forest": {"width": 0.0}}, "forest.width", "greater than 0"),
    ({"forest": {"height": -5.0}}, "forest.height", "greater than 0"),
    ({"forest": {"density": -0.1}}, "forest.density", "greater than or equal to 0"),
    ({"forest": {"density": "dense"}}, "forest.density", "valid number"),
    ({"forest": {"density": 1e4}}, "forest.density", "limit"),
    ({"forest": {"radius": -0.3}}, "forest.radius.value", "greater than 0"),
    ({"forest": {"radius": {"dist": "weibull"}}}, "forest.radius.dist", "'fixed', 'uniform' or 'lognormal'"),
    ({"forest": {"radius": {"dist": "uniform", "low": 0.5, "high": 0.2}}}, "forest.radius", "low <= high"),
    ({"forest": {"radius": {"dist": "uniform", "low": 0.5}}}, "forest.radius", "missing high"),
    ({"forest": {"radius": {"dist": "fixed", "value": 0.3, "low": 0.1}}}, "forest.radius", "remove low"),
    ({"forest": {"radius": {"dist": "lognormal", "median": 0.5, "sigma": 0.2, "max": 0.4}}}, "forest.radius",
     "max >= median"),
    ({"robots": {"count": 0}}, "robots.count", "greater than or equal to 1"),
    ({"robots": {"count": 2.5}}, "robots.count", "integer"),
    ({"robots": {"count": True}}, "robots.count", "integer"),
    ({"robots": {"radius": 0.0}}, "robots.radius", "greater than 0"),
    ({"robots": {"max_speed": -1.0}}, "robots.max_speed", "greater than 0"),
    ({"robots": {"max_accel": float("inf")}}, "robots.max_accel", "finite"),
    ({"robots": {"placement": "grid"}}, "robots.placement", "'cluster', 'uniform' or 'points'"),
    ({"robots": {"placement": "points"}}, "robots.points", "one per robot"),
    ({"robots": {"count": 2, "placement": "points", "points": [[1.0, 1.0]]}}, "robots.points", "exactly count = 2"),
    ({"robots": {"points": [[1.0, 1.0]]}}, "robots.points", "only used with placement = 'points'"),
    ({"robots": {"placement": "uniform", "center": [5.0, 5.0]}}, "robots.center", "only used with"),
    ({"robots": {"center": [500.0, 5.0]}}, "robots.center", "must lie in"),
    ({"robots": {"count": 1, "placement": "points", "points": [[0.1, 5.0]]}}, "robots.points.0", "must lie in"),
    ({"robots": {"spread": 0.0}}, "robots.spread", "greater than 0"),
    ({"robots": {"clearance": -0.01}}, "robots.clearance", "greater than or equal to 0"),
    ({"robots": {"avoidance_range": -1.0}}, "robots.avoidance_range", "greater than or equal to 0"),
    ({"robots": {"control_hz": 0.0}}, "robots.control_hz", "greater than 0"),
    ({"robots": {"control_hz": 15.0}}, "robots.control_hz", "whole multiple"),
    ({"robots": {"control_hz": 100.0}}, "robots.control_hz", "whole multiple"),
    ({"robots": {"max_speed": 7.0}}, "robots.max_speed", "tunnel"),
    ({"robots": {"radius": 30.0}}, "robots.radius", "does not fit"),
    ({"channel": {"range": 0.0}}, "channel.range", "greater than 0"),
    ({"channel": {"beta": -2.0}}, "channel.beta", "greater than 0"),
    ({"channel": {"beta_model": "linear"}}, "channel.beta_model", "'constant', 'exponential' or 'inverse-square'"),
    ({"channel": {"decay_length": 0.0}}, "channel.decay_length", "greater than 0"),
    ({"channel": {"planning_range": 5.0}}, "channel.planning_range", ">= range"),
    ({"physics_hz": 0.0}, "physics_hz", "greater than 0"),
    ({"substeps": 0}, "substeps", "greater than or equal to 1"),
    ({"source": 15}, "source", "robot index in [0, robots.count = 15)"),
    ({"source": -1}, "source", "greater than or equal to 0"),
])
def test_each_invalid_field_is_named_with_the_allowed_values(data, field, hint):
    with pytest.raises(ConfigError) as exc:
        WorldConfig.from_dict(data)
    msg = str(exc.value)
    lines = [line.strip() for line in msg.splitlines()[1:]]
    assert any(line.startswith(field + ":") and hint in line for line in lines), msg


def test_all_problems_are_reported_at_once_with_the_offending_value():
    with pytest.raises(ConfigError) as exc:
        WorldConfig.from_dict({"robots": {"count": -3, "radius": "big"}, "channel": {"range": -1.0}})
    msg = str(exc.value)
    assert msg.startswith("invalid WorldConfig:")
    assert "robots.count" in msg and "(got -3)" in msg
    assert "robots.radius" in msg and "(got 'big')" in msg
    assert "channel.range" in msg and "(got -1.0)" in msg


def test_tunnelling_bound_follows_physics_rate():
    # max_speed / physics_hz <= radius / 2, so a faster robot needs a faster physics rate
    WorldConfig.from_dict({"robots": {"max_speed": 6.25}})
    with pytest.raises(ConfigError, match="robots.max_speed"):
        WorldConfig.from_dict({"robots": {"max_speed": 6.3}})
    WorldConfig.from_dict({"robots": {"max_speed": 6.3, "control_hz": 10.0}, "physics_hz": 100.0})


def test_file_errors_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config file"):
        WorldConfig.from_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[forest\nwidth = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        WorldConfig.from_toml(bad)
    typed = tmp_path / "typed.toml"
    typed.write_text('[robots]\ncount = "many"\n')
    with pytest.raises(ConfigError, match=r"typed.toml: invalid WorldConfig:\n  robots.count"):
        WorldConfig.from_toml(typed)
    with pytest.raises(ConfigError, match="must be a table"):
        WorldConfig.from_dict([1, 2])  # type: ignore[arg-type]


def test_updated_merges_and_validates():
    cfg = WorldConfig().updated({"robots": {"count": 40}, "forest": {"density": 0.05}})
    assert cfg.robots.count == 40 and cfg.forest.density == 0.05 and cfg.forest.width == 50.0
    with pytest.raises(ConfigError, match="robots.count"):
        cfg.updated({"robots": {"count": 0}})


def test_sections_compose_into_a_larger_model():
    """A scenario config can subclass WorldConfig and inherit loading and errors."""
    from rhcast.sim.config import ConfigModel

    class Policy(ConfigModel):
        name: str = "rhc"

    class Scenario(WorldConfig):
        policy: Policy = Policy()

    sc = Scenario.from_toml_str('[policy]\nname = "open-loop"\n[robots]\ncount = 4\n')
    assert sc.policy.name == "open-loop" and sc.robots.count == 4
    with pytest.raises(ConfigError, match=r"policy\.nme: unknown key \(allowed: name\)"):
        Scenario.from_dict({"policy": {"nme": "x"}})


@pytest.mark.parametrize("spec", [
    {"dist": "fixed", "value": 0.4},
    {"dist": "uniform", "low": 0.2, "high": 0.7},
    {"dist": "lognormal", "median": 0.3, "sigma": 0.5},
    {"dist": "lognormal", "median": 0.3, "sigma": 0.5, "max": 0.6},
])
def test_radius_moments_match_numerical_integration(spec):
    r = TreeRadius.model_validate(spec)
    if r.dist == "fixed":
        pdf, lo, hi = None, r.value, r.value
    elif r.dist == "uniform":
        pdf, lo, hi = (lambda x: 1.0 / (r.high - r.low)), r.low, r.high
    else:
        law = stats.lognorm(s=r.sigma, scale=r.median)
        hi = r.max if r.max is not None else np.inf
        Z = law.cdf(hi)
        pdf, lo = (lambda x: law.pdf(x) / Z), 0.0
    for k in (1, 2):
        expect = r.value ** k if pdf is None else integrate.quad(lambda x: x ** k * pdf(x), lo, hi)[0]
        assert math.isclose(r.moment(k), expect, rel_tol=1e-7)
    assert r.support[0] <= r.support[1]


def test_truncated_lognormal_samples_follow_the_truncated_law():
    r = TreeRadius.model_validate({"dist": "lognormal", "median": 0.3, "sigma": 0.6, "max": 0.5})
    x = r.sample(np.random.default_rng(3), 4000)
    assert x.max() <= 0.5
    law = stats.lognorm(s=0.6, scale=0.3)
    cdf = lambda v: np.minimum(law.cdf(v) / law.cdf(0.5), 1.0)  # noqa: E731
    assert stats.kstest(x, cdf).pvalue > 1e-3


def test_section_models_validate_on_their_own():
    assert ForestConfig(width=10.0).height == 50.0
    assert RobotConfig(count=3).count == 3
    with pytest.raises(Exception):
        ChannelConfig(range=-1.0)


@pytest.mark.parametrize("physics_hz, expect", [(50.0, 10.0), (25.0, 25.0 / 3), (100.0, 10.0), (7.0, 7.0)])
def test_default_control_rate_divides_the_physics_rate(physics_hz, expect):
    cfg = WorldConfig.from_dict({"physics_hz": physics_hz, "robots": {"max_speed": 0.4}})
    assert cfg.control_hz == pytest.approx(expect)
    assert WorldConfig.from_dict({"robots": {"control_hz": 25.0}}).control_hz == 25.0
