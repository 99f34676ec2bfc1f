"""envs/real.py without devices: RealCarConfig.validate at the edges of every rule (the last
value accepted, the first refused, the flag named), make_real_car's command-box check before
any device is touched, and the command-line flags a resumed run takes."""
import pytest

import envs
from envs.real import RealCarConfig, _given_flags, make_real_car

POSITIVE = ["baud", "speed_limit", "erpm_limit", "steering_limit", "brake_current",
            "watchdog_periods", "scan_timeout", "sensor_timeout", "max_crc_errors",
            "connect_timeout", "write_timeout", "wheelbase"]
NON_NEGATIVE = ["reverse_speed_limit", "imu_frozen_ticks", "stop_timeout", "manual_speed",
                "manual_steering"]
SIGNS = ["odometry_sign", "yaw_rate_sign", "accel_x_sign", "accel_y_sign"]
EVENT_NUMBERS = ["deadman_button", "takeover_button", "speed_axis", "steering_axis"]


def smallest(name):
    return 1 if isinstance(getattr(RealCarConfig(), name), int) else 1e-9


ACCEPTED = ([{n: smallest(n)} for n in POSITIVE] + [{n: 0} for n in NON_NEGATIVE]
            + [{n: -1.0} for n in SIGNS]
            + [{"speed_to_erpm_gain": 1e-9}, {"steering_to_servo_gain": -1e-9},
               {"servo_min": 0.0, "servo_max": 1.0}, {"servo_min": 0.5, "servo_max": 0.5000001},
               {"watchdog_periods": 1.75}, {"pause_periods": 2.0}, {"lidar_port": 1},
               {"lidar_port": 65535}, {"deadman": False, "gamepad": ""},
               {"deadman_button": 0, "takeover_button": 255},
               {"speed_axis": 255, "steering_axis": 0}])
REFUSED = ([({n: 0}, f"--real-car.{n.replace('_', '-')} must be > 0") for n in POSITIVE]
           + [({n: -1 if n == "imu_frozen_ticks" else -1e-9},
               f"--real-car.{n.replace('_', '-')} must be >= 0") for n in NON_NEGATIVE]
           + [({n: 0.5}, f"--real-car.{n.replace('_', '-')} must be 1 or -1") for n in SIGNS]
           + [({n: -1}, f"--real-car.{n.replace('_', '-')} must be 0..255")
              for n in EVENT_NUMBERS]
           + [({n: 256}, f"--real-car.{n.replace('_', '-')} must be 0..255")
              for n in ("speed_axis", "steering_axis")]
           + [({"speed_to_erpm_gain": 0.0}, "--real-car.speed-to-erpm-gain must not be 0"),
              ({"steering_to_servo_gain": 0.0}, "--real-car.steering-to-servo-gain must not"),
              ({"servo_min": 0.5, "servo_max": 0.5}, "0 <= min < max <= 1"),
              ({"servo_min": -1e-9}, "0 <= min < max <= 1"),
              ({"servo_max": 1.0000001}, "0 <= min < max <= 1"),
              ({"watchdog_periods": 1.7500001}, "--real-car.watchdog-periods must be <= 1.75"),
              ({"pause_periods": 1.999}, "--real-car.pause-periods must be >= 2"),
              ({"lidar_port": 0}, "--real-car.lidar-port must be 1..65535"),
              ({"lidar_port": 65536}, "--real-car.lidar-port must be 1..65535"),
              ({"deadman_button": 3, "takeover_button": 3}, "must differ, both are 3"),
              ({"gamepad": ""}, "--real-car.gamepad must not be empty"),
              ({"port": ""}, "--real-car.port and --real-car.lidar-host must not be empty"),
              ({"lidar_host": ""}, "--real-car.port and --real-car.lidar-host"),
              ({"manual_speed": float("inf")}, "--real-car.manual-speed must be finite"),
              ({"speed_to_erpm_offset": float("nan")},
               "--real-car.speed-to-erpm-offset must be finite")])


@pytest.mark.parametrize("kw", ACCEPTED)
def test_last_accepted_values(kw):
    assert RealCarConfig(**kw).validate() is not None


@pytest.mark.parametrize("kw, message", REFUSED)
def test_first_refused_values(kw, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.").replace("(", r"\(")):
        RealCarConfig(**kw).validate()


def test_every_positive_rule_refuses_a_negative_too():
    for n in POSITIVE:
        with pytest.raises(ValueError, match=f"must be > 0, got -"):
            RealCarConfig(**{n: -1}).validate()


@pytest.mark.parametrize("env_kw, car_kw, flag", [
    ({"speed_max": 3.0}, {"speed_limit": 2.9}, "speed-limit"),
    ({"speed_min": -1.0}, {"reverse_speed_limit": 0.9}, "reverse-speed-limit"),
    ({"steer_max": 0.4}, {"steering_limit": 0.39}, "steering-limit")])
def test_a_command_box_beyond_the_car_s_clamps_is_refused_before_connecting(env_kw, car_kw,
                                                                              flag):
    cfg = RealCarConfig(port="/nonexistent/tty", connect_timeout=0.05, **car_kw)
    with pytest.raises(ValueError, match=f"--real-car.{flag} "):
        make_real_car(cfg, envs.EnvConfig(**env_kw))
    # at the clamp exactly (and within 1e-9 of it) the box is fine: the next thing is the
    # (missing) device
    at = dict(car_kw)
    key = next(iter(at))
    at[key] = abs(next(iter(env_kw.values())))
    with pytest.raises(envs.RealCarUnavailable):
        make_real_car(RealCarConfig(port="/nonexistent/tty", connect_timeout=0.05, **at),
                      envs.EnvConfig(**env_kw))
    if key == "speed_limit":  # the tolerance: 1e-9 beyond the clamp still passes
        with pytest.raises(envs.RealCarUnavailable):
            make_real_car(RealCarConfig(port="/nonexistent/tty", speed_limit=3.0 - 1e-9),
                          envs.EnvConfig(speed_max=3.0))


def test_given_flags_as_tyro_spells_them():
    argv = ["--resume", "ck.pt", "--env.max_episode_steps=300", "--real-car.no-deadman",
            "--no-save-model", "-x", "--", "value", "--seed", "4", "--exp-name=a=b", "--y"]
    assert _given_flags(argv) == {"resume", "env.max-episode-steps", "real-car.no-deadman",
                                  "real-car.deadman", "no-save-model", "save-model", "seed",
                                  "exp-name", "y"}


def test_a_resume_notes_only_the_flags_given(capsys, monkeypatch):
    from dataclasses import dataclass, field

    @dataclass
    class Args:  # the shape of the scripts' Args
        seed: int = 1
        env: envs.EnvConfig = field(default_factory=envs.EnvConfig)
        real_car: RealCarConfig = field(default_factory=RealCarConfig)

    # the checkpoint differs from today's defaults in a flag not given (--env.w-v): no note
    saved = Args(seed=3, env=envs.EnvConfig(w_v=2.0), real_car=RealCarConfig(port="/dev/a"))
    cli = Args(seed=4, real_car=RealCarConfig(port="/dev/b"))
    monkeypatch.setattr("sys.argv", ["sac.py", "--seed", "4", "--real-car.port", "/dev/b"])
    out = envs.real.resume_settings(saved, cli, ())  # the flags from sys.argv
    assert (out.seed, out.env.w_v, out.real_car.port) == (3, 2.0, "/dev/b")
    assert capsys.readouterr().out.splitlines() == [
        "note: --seed 4 is ignored on --resume: the run keeps 3 from its checkpoint"]
