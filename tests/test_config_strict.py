"""EnvConfig.validate at the edges of every rule: the last value accepted and the first refused."""
import pytest

from envs import EnvConfig

ACCEPTED = [{"num_beams": 1081}, {"steer_max": 0.4189 + 1e-9}, {"wall_radius": 0.6},
            {"inner_radius": 0.7, "wall_radius": 1.5},  # a ring exactly 0.8 m wide
            {"inner_radius": 0.0, "wall_radius": 0.7},  # no inner wall: no ring rule
            {"w_v": 0.0, "w_c": 0.0, "collision_margin": 0.0, "obs_delay": 0},
            {"speed_min": 2.99, "speed_max": 3.0}, {"tyre_model": "linear"},
            {"tyre_model": "saturating"}, {"dynamics": "gym"}, {"dynamics": "corrected"}]
REFUSED = [({"num_beams": 1082}, "--env.num-beams must be <= 1081"),
           ({"steer_max": 0.4190}, "--env.steer-max must be <= 0.4189"),
           ({"wall_radius": 0.599}, "--env.wall-radius must be >= 0.6"),
           ({"inner_radius": 0.71, "wall_radius": 1.5}, "narrower than 0.8 m"),
           ({"inner_radius": 0.5, "wall_radius": 1.2}, "narrower than 0.8 m"),
           ({"speed_min": 3.0, "speed_max": 3.0}, "--env.speed-min"),
           ({"w_v": float("inf")}, "--env.w-v must be finite"),
           ({"history": 0}, "--env.history must be > 0"),
           ({"w_c": -1e-9}, "--env.w-c must be >= 0"),
           ({"tyre_model": "Linear"}, "--env.tyre-model"),
           ({"dynamics": "Corrected"}, "--env.dynamics")]


@pytest.mark.parametrize("kw", ACCEPTED)
def test_last_accepted_values(kw):
    assert EnvConfig(**kw).validate() is not None


@pytest.mark.parametrize("kw, message", REFUSED)
def test_first_refused_values(kw, message):
    with pytest.raises(ValueError, match=message):
        EnvConfig(**kw).validate()


def test_field_overrides_parse_as_the_fields_types():
    from dataclasses import dataclass

    from envs.config import parse_overrides

    @dataclass
    class C:
        rate: float = 0.5
        count: int = 3
        on: bool = True
        name: str = "a"

    assert parse_overrides(C, ["rate=2", "count=7", "on=no", "name=b"], "--x") == {
        "rate": 2.0, "count": 7, "on": False, "name": "b"}
    assert parse_overrides(C, ["on=TRUE"], "--x") == {"on": True}
    assert parse_overrides(C, ["on=yes"], "--x") == {"on": True}
    assert parse_overrides(C, ["name=a=b"], "--x") == {"name": "a=b"}  # split at the first =
    assert parse_overrides(C, ["on=1", " count =4"], "--x") == {"on": True, "count": 4}
    assert type(parse_overrides(C, ["rate=2"], "--x")["rate"]) is float
    assert parse_overrides(C, [], "--x") == {}
    with pytest.raises(ValueError, match=r"^--x 'nope=1': expected FIELD=VALUE with FIELD one "
                                         r"of C's fields$"):
        parse_overrides(C, ["nope=1"], "--x")
    with pytest.raises(ValueError, match="expected FIELD=VALUE"):
        parse_overrides(C, ["rate"], "--x")
    with pytest.raises(ValueError, match=r"^--x 'count=2.5': '2.5' is not a int$"):
        parse_overrides(C, ["count=2.5"], "--x")
    assert parse_overrides(EnvConfig, ["wall-radius=3.5"], "--env") == {"wall_radius": 3.5}
