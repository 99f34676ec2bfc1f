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
