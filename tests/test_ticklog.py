"""The run log (envs/ticklog.py): what a sim run sends is what is read back, message for message;
the fast encoders write the bytes of the library's own; a killed writer leaves a file that
reads up to its last chunk; a resume starts a new file; the scripts' --log-ticks."""
import glob
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

import envs
from envs import EnvConfig, ticklog
from script_runs import assert_driving_logged_as_driven, run_script

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class BackOut:
    """A base policy of known output: forward on a curve, or back out when a wall is close."""

    def __call__(self, reading):
        ahead = np.nanmin(reading.scan[500:581])
        return np.array([-0.5, 0.0]) if ahead < 0.6 else np.array([1.0, 0.3])

    def seed(self, seed):
        pass


class Recording:
    """Wraps a car: keeps every reading it hands the MDP, in order."""

    def __init__(self, car):
        self.car, self.readings = car, []

    def _keep(self, r):
        self.readings.append((r.speed, r.steering, r.yaw_rate, r.accel_x, r.accel_y,
                              r.stamp, r.scan.copy()))
        return r

    def start(self, seed):
        return self._keep(self.car.start(seed))

    def step(self, speed, steering):
        return self._keep(self.car.step(speed, steering))

    def resume(self):
        return self._keep(self.car.resume())

    def hold(self):
        self.car.hold()

    def close(self):
        self.car.close()

    def info(self):
        return self.car.info()


class Still:
    """The base policy of the killed child: stand still (never used: no wall comes close)."""

    def __call__(self, reading):
        return np.array([0.0, 0.0])

    def seed(self, seed):
        pass


def f32(x):
    return np.float32(x).item()


def test_a_sim_run_reads_back_exactly_what_was_sent(tmp_path):
    env = envs.make(EnvConfig(wall_radius=1.5, lidar_noise=0.01, max_episode_steps=200),
                    residual=True, base=BackOut())
    env.car = Recording(env.car)
    log = envs.log_ticks(env, str(tmp_path), script="test")
    rng = np.random.default_rng(0)
    sent = []  # per learner step: learner action, applied, base, override, reward, terminated
    env.reset(seed=3)
    episodes = 0
    while episodes < 3:
        a = rng.uniform([0.5, -0.4], [2.0, 0.4])  # on top of the base action: into a wall
        if len(sent) == 5:
            a = np.array([np.nan, 0.0])  # a learner NaN: the base action goes out instead
        _, reward, term, trunc, info = env.step(a)
        sent.append((a, info["applied_action"], info["base_action"], info["override"], reward,
                     term))
        if term or trunc:
            episodes += 1
            env.reset()
    env.close()
    run = ticklog.read_log(log.path, scans=True)
    assert run.complete and run.problem is None
    readings = env.car.readings
    assert len(run) == len(readings) == log.ticks
    assert run.tick.tolist() == list(range(len(run)))
    for i, (v, d, w, ax, ay, stamp, scan) in enumerate(readings):
        assert (run.speed[i], run.steering[i], run.yaw_rate[i]) == (v, d, w)
        assert (run.accel_x[i], run.accel_y[i], run.car_stamp[i]) == (ax, ay, stamp)
        # LaserScan ranges are float32 (NaN = no return both ways)
        np.testing.assert_array_equal(run.scan[i], scan.astype(np.float32))
    learner = np.flatnonzero(run.phase == ticklog.PHASES.index("learner"))
    assert len(learner) == len(sent)
    for i, (a, applied, base, override, reward, term) in zip(learner, sent):
        # AckermannDrive holds float32; Tick's reward is float64
        assert run.applied[i].tolist() == [f32(applied[0]), f32(applied[1])]
        assert run.base[i].tolist() == [f32(base[0]), f32(base[1])]
        np.testing.assert_array_equal(run.learner[i], np.asarray(a, dtype=np.float32))
        assert (run.override[i], run.reward[i], run.terminated[i]) == (override, reward, term)
    assert run.nonfinite_action[learner[5]] and run.applied[learner[5]].tolist() == \
        run.base[learner[5]].tolist()
    # every tick of the reset phase: the base policy's command, no learner action, no reward
    reset = run.phase == ticklog.PHASES.index("reset")
    assert reset.sum() > 0
    np.testing.assert_array_equal(run.applied[reset], run.base[reset])
    assert np.isnan(run.learner[reset]).all() and np.isnan(run.reward[reset]).all()
    # a start, then per episode: a resume after each end; markers in order
    phases = [ticklog.PHASES[p] for p in run.phase]
    assert phases[0] == "start" and phases.count("resume") == 3
    kinds = [e[2] for e in run.events]
    assert kinds[0] == "log_start" and kinds[-1] == "close"
    assert kinds.count("episode_end") == 3 and kinds.count("episode_start") == 4
    assert run.episode.max() == 3 and run.metadata["script"] == "test"
    assert np.isnan(run.compute_time[0]) and (run.compute_time[learner] >= 0).all()
    assert (run.deadman == -1).all() and not run.takeover.any()  # the sim has neither


def library_encoder(definition):
    from mcap_ros2._dynamic import serialize_dynamic
    name, text = definition
    return serialize_dynamic(name, text)[name]


def header(ns, frame):
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame}


NS = 1_765_432_109_876_543_210


def test_the_fast_encoders_write_the_library_s_bytes():
    """Each struct-packed message is byte for byte what mcap-ros2-support's own encoder writes
    from the ros2msg definition (NaN scan ranges as +inf: REP 117, no return)."""
    ranges = np.linspace(0.05, 19.9, 1081)
    ranges[[0, 7, 1080]] = np.nan
    assert ticklog.encode_scan(NS, ranges) == library_encoder(ticklog.LASER_SCAN)({
        "header": header(NS, "laser"), **ticklog.SCAN_GEOMETRY,
        "ranges": np.where(np.isnan(ranges), np.inf, ranges).astype(np.float32).tolist(),
        "intensities": []})
    assert ticklog.encode_drive(NS, (2.5, -0.3)) == library_encoder(ticklog.ACKERMANN)({
        "header": header(NS, "base_link"), "drive": {
            "steering_angle": -0.3, "steering_angle_velocity": 0.0, "speed": 2.5,
            "acceleration": 0.0, "jerk": 0.0}})
    nan = float("nan")
    assert ticklog.encode_imu(NS, 1.25, -3.5, 0.75) == library_encoder(ticklog.IMU)({
        "header": header(NS, "imu"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "orientation_covariance": [-1.0] + [0.0] * 8,
        "angular_velocity": {"x": nan, "y": nan, "z": 1.25},
        "angular_velocity_covariance": [0.0] * 9,
        "linear_acceleration": {"x": -3.5, "y": 0.75, "z": nan},
        "linear_acceleration_covariance": [0.0] * 9})
    tick = {"tick": 2**40 + 3, "episode": 7, "episode_step": 123, "phase": 2,
            "car_stamp": 12.34, "speed": 2.1, "steering": -0.2, "collision": True,
            "override": False, "nonfinite_action": True, "reward": -1.5, "terminated": True,
            "truncated": False, "compute_time": 0.004, "step_time": 0.016, "overrun": True,
            "deadman": -1, "takeover": True}
    assert ticklog.encode_tick(NS, tick) == library_encoder(ticklog.TICK)(
        {"header": header(NS, "base_link"), **tick})
    g = ticklog.SCAN_GEOMETRY  # the UST-20LX: 270 deg in 0.25 deg steps, centred ahead
    assert g["angle_min"] == pytest.approx(-np.radians(135)) and \
        g["angle_increment"] == pytest.approx(np.radians(0.25))


def test_message_definitions_parse_to_the_ros_fields():
    """The ros2msg text parses to the fields and types of the ROS 2 definitions (sensor_msgs,
    ackermann_msgs, as published), each dependency included."""
    from mcap_ros2._dynamic import generate_dynamic
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string
    f32s = ["float32"] * 7
    want = {
        "sensor_msgs/msg/LaserScan": list(zip(
            ["std_msgs/Header"] + f32s + ["float32[]", "float32[]"],
            ["header", "angle_min", "angle_max", "angle_increment", "time_increment",
             "scan_time", "range_min", "range_max", "ranges", "intensities"])),
        "sensor_msgs/msg/Imu": list(zip(
            ["std_msgs/Header", "geometry_msgs/Quaternion", "float64[9]",
             "geometry_msgs/Vector3", "float64[9]", "geometry_msgs/Vector3", "float64[9]"],
            ["header", "orientation", "orientation_covariance", "angular_velocity",
             "angular_velocity_covariance", "linear_acceleration",
             "linear_acceleration_covariance"])),
        "ackermann_msgs/msg/AckermannDriveStamped": [("std_msgs/Header", "header"),
                                                     ("ackermann_msgs/AckermannDrive", "drive")],
        "ackermann_msgs/AckermannDrive": list(zip(
            ["float32"] * 5, ["steering_angle", "steering_angle_velocity", "speed",
                              "acceleration", "jerk"])),
        "std_msgs/Header": [("builtin_interfaces/Time", "stamp"), ("string", "frame_id")],
        "builtin_interfaces/Time": [("int32", "sec"), ("uint32", "nanosec")],
        "geometry_msgs/Vector3": [("float64", "x"), ("float64", "y"), ("float64", "z")],
        "geometry_msgs/Quaternion": [("float64", c) for c in "xyzw"],
    }
    got = {}
    for name, text in (ticklog.LASER_SCAN, ticklog.IMU, ticklog.ACKERMANN):
        assert name in generate_dynamic(name, text)  # the library reads it, dependencies too
        parts = text.split("=" * 80 + "\n")
        for k, part in enumerate(parts):
            full = name if k == 0 else part.split("\n", 1)[0][len("MSG: "):]
            body = part if k == 0 else part.split("\n", 1)[1]
            pkg, short = full.split("/")[0], full.split("/")[-1]
            got[full] = [(str(f.type), f.name) for f in
                         parse_message_string(pkg, short, body).fields]
    assert got == want


KILLED_CHILD = """
import sys, time, numpy as np
import envs
from envs import EnvConfig
class Straight:
    def __call__(self, r): return np.array([0.0, 0.0])
    def seed(self, s): pass
env = envs.make(EnvConfig(wall_radius=8.0, lidar_noise=0.01, max_episode_steps=100000),
                base=Straight())
log = envs.log_ticks(env, sys.argv[1])
env.reset(seed=1)
i = 0
while True:
    env.step(np.array([1.5, 0.25]))
    i += 1
    if i == 400:
        while log._queue.qsize():  # the writer has taken every tick so far
            time.sleep(0.01)
        print("ready", flush=True)  # the parent kills it while it goes on driving
"""


def test_a_killed_writer_leaves_a_file_readable_up_to_its_last_chunk(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", KILLED_CHILD, str(tmp_path)],
                            env={**os.environ, "PYTHONPATH": REPO}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    (path,) = glob.glob(str(tmp_path / "ticks-*.mcap"))
    run = ticklog.read_log(path)
    assert not run.complete and "killed" in run.problem
    # the last chunk closes at about 256 kB (~55 ticks); at most one chunk plus the tick in
    # the writer's hands may be lost of the 400 queued
    per_chunk = ticklog.CHUNK_BYTES // 4300 + 1
    assert len(run) >= 400 - per_chunk - 1
    assert run.tick.tolist() == list(range(len(run)))
    # the rows read are the drive itself: the same sim, rerun here, gives the same speeds
    env = envs.make(EnvConfig(wall_radius=8.0, lidar_noise=0.01, max_episode_steps=100000),
                    base=Still())
    env.reset(seed=1)
    speeds = [env.unwrapped.reading.speed]
    for _ in range(len(run) - 1):
        env.step(np.array([1.5, 0.25]))
        speeds.append(env.unwrapped.reading.speed)
    assert run.speed.tolist() == speeds
    # recovered into a complete file (summary, index, footer: what ros2 bag play needs)
    fixed = str(tmp_path / "recovered.mcap")
    copied, why = ticklog.recover(path, fixed)
    assert why == "it ends mid-record" and copied > 0
    again = ticklog.read_log(fixed)
    assert again.complete and again.speed.tolist() == speeds
    from mcap.reader import make_reader
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == copied and summary.chunk_indexes


def test_a_restored_env_marks_where_its_log_starts(tmp_path):
    """An exact resume (the sim) does not reset: the new file's first marker after log_start
    says where the saved run stood, and its ticks go on from there."""
    env = envs.make(EnvConfig(lidar_noise=0.0), base=BackOut())
    env.reset(seed=1)
    for _ in range(3):
        env.step(np.array([1.0, 0.0]))
    saved = env.unwrapped.snapshot()
    env2 = envs.make(EnvConfig(lidar_noise=0.0), base=BackOut())
    log = envs.log_ticks(env2, str(tmp_path))
    env2.unwrapped.restore(saved)
    env2.reset()  # saved mid-episode: a reset-free reset first
    env2.step(np.array([1.0, 0.0]))
    env2.close()
    kinds = [(e[2], e[3]) for e in ticklog.read_log(log.path).events]
    assert [k for k, _ in kinds][:2] == ["log_start", "restored"]
    restored = kinds[1][1]
    assert restored["episode_steps"] == 3
    assert restored["pose"] == pytest.approx(list(saved["car"]["state"][:2]) + [saved["car"]["state"][4]])
    assert len(ticklog.read_log(log.path)) == 2  # the reset's resume reading and one step


def test_a_resume_starts_a_new_file_and_the_old_one_stays(tmp_path):
    paths, sizes = [], []
    for k in range(2):
        env = envs.make(EnvConfig(lidar_noise=0.0), base=BackOut())
        log = envs.log_ticks(env, str(tmp_path))
        env.reset(seed=k)
        for _ in range(5 + k):
            env.step(np.array([1.0, 0.0]))
        env.close()
        paths.append(log.path)
        sizes.append(os.path.getsize(log.path))
    assert [os.path.basename(p) for p in paths] == ["ticks-000.mcap", "ticks-001.mcap"]
    assert [len(ticklog.read_log(p)) for p in paths] == [6, 7]
    assert os.path.getsize(paths[0]) == sizes[0]


def test_unreadable_logs_raise_one_line(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(ticklog.LogError, match="not an MCAP file"):
        ticklog.read_log(str(junk))
    with pytest.raises(ticklog.LogError, match="no such file"):
        ticklog.read_log(str(tmp_path / "missing.mcap"))


def test_mppi_log_ticks_records_every_step(tmp_path):
    p = run_script("mppi.py", tmp_path, "--log-ticks", "--total-episodes", "2",
                   "--env.max-episode-steps", "15", "--num-samples", "64",
                   "--env.base-samples", "64", timeout=300)
    assert p.returncode == 0, p.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "ticks-000.mcap"))
    run = ticklog.read_log(path)
    assert run.complete and run.metadata["script"] == "mppi"
    assert (run.phase == ticklog.PHASES.index("learner")).sum() == 30


SCRIPT_RUNS = {  # tiny runs of 4 episodes, each with learner updates (or none: mppi)
    "sac.py": ["--learning-starts", "30", "--batch-size", "16", "--hidden-dim", "32",
               "--threads", "1"],
    "ppo.py": ["--num-steps", "30", "--minibatch-size", "16", "--threads", "1"],
    "tdmpc2.py": ["--model-size", "1", "--enc-dim", "32", "--mlp-dim", "32", "--latent-dim",
                  "16", "--num-samples", "32", "--num-elites", "8", "--num-pi-trajs", "4",
                  "--batch-size", "16", "--seed-steps", "30", "--threads", "1"],
    "mppi.py": ["--num-samples", "64", "--env.base-samples", "64"],
}


@pytest.mark.parametrize("script", [*sorted(SCRIPT_RUNS), "ppo.py --num-envs 2"])
def test_each_script_logs_the_driving_measures_of_the_episode_it_drove(tmp_path, script):
    """charts/mean_speed, slow_share and speed_sign_changes (the table of the paper's real-world
    failure modes) per episode, against the same run's tick log: a script that reads them after
    the reset-free reset has started the next episode's count logs zeros (sac.py did)."""
    name, *more = script.split()
    p = run_script(name, tmp_path, "--log-ticks", "--total-episodes", "4",
                   "--env.max-episode-steps", "20", *SCRIPT_RUNS[name], *more, timeout=300)
    assert p.returncode == 0, p.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    assert assert_driving_logged_as_driven(run_dir) == 4


def test_a_failing_disk_stops_the_log_with_one_warning_and_the_run_goes_on(tmp_path, capsys):
    env = envs.make(EnvConfig(lidar_noise=0.0), base=BackOut())
    log = envs.log_ticks(env, str(tmp_path))

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    log._mcap.add_message = full
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.array([1.0, 0.0]))  # never raises: logging must not stop the car
    env.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stopped" in err[0] and "No space left" in err[0]
    assert log.error is not None and not log._thread.is_alive()


class Counting:
    """A car whose ``overruns`` counter (the real car's missed ticks) the test sets."""

    def __init__(self, overruns):
        self.overruns = overruns


def test_record_writes_every_field_by_hand(tmp_path):
    """TickLog.record on hand-made readings and times: the timing fields, the overrun rule
    (the loop's own gap, or the real car's counter once it has one), the command stamp, the
    episode count, the car clock's restart, the gamepad flags and the events."""
    P = ticklog.PERIOD

    def r(stamp, speed=1.0):
        return envs.Reading(speed=speed, steering=0.1, yaw_rate=0.2, accel_x=0.3, accel_y=0.4,
                            scan=np.full(1081, 2.0), stamp=stamp)

    log = ticklog.TickLog(str(tmp_path / "t.mcap"), {"who": "test"})
    cmd = dict(applied=(1.0, 0.1), base=(0.5, 0.0), learner=(0.5, 0.1))
    log.record("start", r(0.0), False, sent=10.0, arrived=10.0)
    log.record("learner", r(0.02), False, sent=10.005, arrived=10.021, override=True,
               reward=0.7, episode_step=1, info={"deadman": True, "takeover": False}, **cmd)
    log.record("learner", r(0.04), True, sent=10.050, arrived=10.061, terminated=True,
               episode_step=2, info={"deadman": False, "takeover": True}, nonfinite=True, **cmd)
    log.record("resume", r(0.0), True, sent=10.07, arrived=10.07)  # the car's clock restarted
    log.record("reset", r(0.02), True, sent=10.08, arrived=10.09, car=Counting(3),
               applied=(-0.5, 0.0), base=(-0.5, 0.0))
    log.record("reset", r(0.04), False, sent=10.095, arrived=10.11, car=Counting(4),
               applied=(-0.5, 0.0), base=(-0.5, 0.0))
    log.record("reset", r(0.06), False, sent=10.16, arrived=10.17, car=Counting(4),
               applied=(-0.5, 0.0), base=(-0.5, 0.0), truncated=True, episode_step=0)
    log.record("start", r(0.08), False, sent=10.2, arrived=10.2)
    assert (log.ticks, log.episode) == (8, 2)
    # details that JSON cannot hold as they are: a dataclass, an array, anything else as text
    log.event("detail", {"cfg": envs.RealCarConfig(port="/dev/x"), "a": np.array([1, 2]),
                         "path": tmp_path.name, "obj": complex(1, 2)})
    log.close()
    log.record("learner", r(0.1), False, sent=11.0, arrived=11.0, **cmd)  # after close: ignored
    log.event("late")
    assert log.ticks == 8
    run = ticklog.read_log(log.path)
    assert run.complete and run.metadata == {"who": "test"}
    assert [ticklog.PHASES[p] for p in run.phase] == ["start", "learner", "learner", "resume",
                                                      "reset", "reset", "reset", "start"]
    assert run.episode.tolist() == [0, 0, 0, 1, 1, 1, 1, 2]
    assert run.episode_step.tolist() == [0, 1, 2, 0, 0, 0, 0, 0]
    # compute: the command's send less the previous reading's arrival; step: arrival less send
    np.testing.assert_allclose(run.compute_time, [np.nan, 0.005, 0.029, np.nan, 0.01, 0.005,
                                                  0.05, np.nan], atol=1e-9)
    np.testing.assert_allclose(run.step_time, [np.nan, 0.016, 0.011, np.nan, 0.01, 0.015, 0.01,
                                               np.nan], atol=1e-9)
    # over a period by the loop's gap until the car has a counter, then only by the counter
    # (3 -> 4 at tick 5; still 4 at tick 6 although the gap was 50 ms)
    assert run.overrun.tolist() == [False, False, True, False, False, True, False, False]
    assert run.deadman.tolist() == [-1, 1, 0, -1, -1, -1, -1, -1]
    assert run.takeover.tolist() == [False, False, True, False, False, False, False, False]
    assert run.override.tolist() == [False, True, False, False, False, False, False, False]
    assert run.nonfinite_action.tolist() == [False, False, True] + [False] * 5
    assert run.collision.tolist() == [False, False, True, True, True, False, False, False]
    assert run.terminated.tolist() == [False, False, True] + [False] * 5
    assert run.truncated.tolist() == [False] * 6 + [True, False]
    assert run.reward[1] == 0.7 and np.isnan(run.reward[[0, 2, 3]]).all()
    assert run.car_stamp.tolist() == [0.0, 0.02, 0.04, 0.0, 0.02, 0.04, 0.06, 0.08]
    assert (run.speed == 1.0).all() and (run.yaw_rate == np.float64(0.2)).all()
    # tick stamps: the car's clock on the log's UTC anchor; its restart at tick 3 continues one
    # period after the last stamp
    ms = (run.log_time - run.log_time[0]) / 1e6
    assert ms.tolist() == [0, 20, 40, 60, 80, 100, 120, 140]
    assert np.isnan(run.applied[[0, 3, 7]]).all() and np.isnan(run.learner[4:]).all()
    assert run.applied[4].tolist() == [-0.5, 0.0] and run.learner[1].tolist() == [0.5, f32(0.1)]
    # a command is stamped its compute time after the previous reading, within the period
    from mcap.reader import make_reader
    with open(log.path, "rb") as f:
        drive = [m.log_time for _, ch, m in make_reader(f).iter_messages(topics=["/drive"])]
    t0 = run.log_time[0]
    assert [d - t0 for d in drive] == [5_000_000, 20_000_000 + round(P * 1e9) - 1,
                                       60_000_000 + 10_000_000, 80_000_000 + 5_000_000,
                                       100_000_000 + round(P * 1e9) - 1]
    kinds = [(e[2], e[3]) for e in run.events]
    assert kinds[0][0] == "log_start" and kinds[0][1]["who"] == "test"
    detail = kinds[3][1]
    assert kinds[3][0] == "detail" and detail["a"] == [1, 2] and detail["obj"] == "(1+2j)"
    assert detail["cfg"]["port"] == "/dev/x" and detail["cfg"]["speed_limit"] == 3.0
    assert kinds[1:3] + kinds[4:] == [("episode_end", {"terminated": True, "steps": 2}),
                                      ("episode_end", {"terminated": False, "steps": 0}),
                                      ("close", {"ticks": 8, "dropped_ticks": 0})]
    assert [e[0] for e in run.events] == [0, 3, 7, 8, 8]  # the tick count when written


def reading_at(stamp, speed=1.0):
    return envs.Reading(speed=speed, steering=0.1, yaw_rate=0.2, accel_x=0.3, accel_y=0.4,
                        scan=np.full(1081, 2.0), stamp=stamp)


def raw_messages(path, topics):
    """(topic, log_time, publish_time, sequence, decoded message) straight from the file."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(ch.topic, m.log_time, m.publish_time, m.sequence, dec)
                for _, ch, m, dec in r.iter_decoded_messages(topics=topics)]


def test_stamps_across_clock_restarts_equal_stamps_and_a_long_run(tmp_path):
    log = ticklog.TickLog(str(tmp_path / "t.mcap"))
    # the car's clock: 0, 20 ms, 40 ms; restart at 0 (then 20, 50, 50 again, 60 ms); a second
    # restart at 0 (then 30 ms); and a reading after 100 s
    stamps = [0.0, 0.02, 0.04, 0.0, 0.02, 0.05, 0.05, 0.06, 0.0, 0.03, 100.03]
    phases = ["start", "learner", "learner", "resume", "reset", "reset", "reset", "reset",
              "start", "learner", "learner"]
    for k, (p, st) in enumerate(zip(phases, stamps)):
        log.record(p, reading_at(st), False, sent=1.0 + k, arrived=1.0 + k)
    log.close()
    assert log.error is None
    run = ticklog.read_log(log.path)
    ns = (run.log_time - run.log_time[0]).tolist()
    ms = 1_000_000
    assert ns == [0, 20 * ms, 40 * ms, 60 * ms, 80 * ms, 110 * ms, 110 * ms, 120 * ms,
                  140 * ms, 170 * ms, 100_030 * ms + 140 * ms]
    assert run.episode.tolist() == [0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2]


def test_the_first_tick_with_a_command_and_the_overrun_edge(tmp_path):
    log = ticklog.TickLog(str(tmp_path / "t.mcap"))
    cmd = dict(applied=(1.0, 0.0), base=(1.0, 0.0))
    # the first record already carries a command (no reading before it to time against), on
    # a car that counts its overruns
    log.record("learner", reading_at(0.0), False, sent=0.0, arrived=0.0, car=Counting(0), **cmd)
    log.record("learner", reading_at(0.02), False, sent=0.02, arrived=0.02, **cmd)  # 20 ms
    log.record("learner", reading_at(0.04), False, sent=0.0400001, arrived=0.05, **cmd)
    log.record("start", reading_at(0.06), False, sent=0.06, arrived=0.06)
    log.record("start", reading_at(0.08), False, sent=0.08, arrived=0.08)  # a new episode
    log.close()
    run = ticklog.read_log(log.path)
    assert np.isnan(run.compute_time[0]) and run.compute_time[1] == 0.02
    # exactly one period is not an overrun; a tenth of a microsecond more is
    assert run.overrun.tolist() == [False, False, True, False, False]
    assert run.episode.tolist() == [0, 0, 0, 1, 2]
    drive = [m[1] for m in raw_messages(log.path, ["/drive"])]
    assert drive[0] == run.log_time[0]  # no compute time: stamped with the reading before


def test_events_carry_their_stamp_episode_and_sequence(tmp_path):
    log = ticklog.TickLog(str(tmp_path / "t.mcap"), {"who": "x"})
    log.record("start", reading_at(0.0), False, sent=0.0, arrived=0.0)
    log.record("learner", reading_at(0.02), True, sent=0.01, arrived=0.02, applied=(1, 0),
               terminated=True, episode_step=1)
    log.record("resume", reading_at(0.04), False, sent=0.04, arrived=0.04)
    log.event("note", {"k": 1})
    log.close()
    assert log.error is None
    events = raw_messages(log.path, ["/events"])
    ticks = {m[3]: m[1] for m in raw_messages(log.path, ["/tick"])}  # sequence -> stamp
    assert [e[4].kind for e in events] == ["log_start", "episode_end", "note", "close"]
    assert [e[4].episode for e in events] == [0, 0, 1, 1]
    assert [e[4].tick for e in events] == [e[3] for e in events] == [0, 2, 3, 3]
    assert events[0][4].detail == '{"file": "t.mcap", "who": "x"}'
    for _, log_time, publish, _, msg in events:
        stamp = msg.header.stamp
        assert log_time == publish == stamp.sec * 10**9 + stamp.nanosec
        assert msg.header.frame_id == ""
    assert events[1][1] == ticks[1] and events[2][1] == ticks[2]  # the last tick's stamp
    assert sorted(ticks) == [0, 1, 2]
    # one channel per topic
    from mcap.reader import make_reader
    with open(log.path, "rb") as f:
        topics = sorted(c.topic for c in make_reader(f).get_summary().channels.values())
    assert topics == ["/drive", "/events", "/imu", "/scan", "/tick"]


def test_an_episode_end_is_on_the_disk_before_the_log_closes(tmp_path):
    import time
    log = ticklog.TickLog(str(tmp_path / "t.mcap"))
    log.record("start", reading_at(0.0), False, sent=0.0, arrived=0.0)
    for k in range(1, 4):
        log.record("learner", reading_at(0.02 * k), False, sent=0.02 * k, arrived=0.02 * k,
                   applied=(1, 0), terminated=k == 3, episode_step=k)
    deadline = time.monotonic() + 3
    while True:  # the writer closes the chunk at the episode's end
        try:
            run = ticklog.read_log(log.path)
            if len(run) == 4:
                break
        except ticklog.LogError:
            pass
        assert time.monotonic() < deadline, "the episode never reached the disk"
        time.sleep(0.02)
    assert not run.complete  # still open: read up to the last chunk
    fixed = str(tmp_path / "fixed.mcap")  # what recover writes: a ros2-profile file of ours
    assert ticklog.recover(log.path, fixed)[0] > 0
    from mcap.reader import make_reader
    with open(fixed, "rb") as f:
        head = make_reader(f).get_header()
    assert (head.profile, head.library) == ("ros2", "rfr ticklog recover")
    with pytest.raises(ticklog.LogError, match="recover writes a new file, not over"):
        ticklog.recover(fixed, fixed)
    # 80 ticks of about 4.4 kB close a 256 kB chunk without any event (mcap's default chunk,
    # 1 MB, would hold them all until the log closes)
    for k in range(4, 84):
        log.record("learner", reading_at(0.02 * k), False, sent=0.02 * k, arrived=0.02 * k,
                   applied=(1, 0), episode_step=k)
    deadline = time.monotonic() + 3
    while len(ticklog.read_log(log.path)) == 4:
        assert time.monotonic() < deadline, "no chunk written after 350 kB of ticks"
        time.sleep(0.02)
    log.close()


def test_a_slow_disk_drops_ticks_counts_them_and_says_so(tmp_path, capsys, monkeypatch):
    import threading
    import time
    entered, release = threading.Event(), threading.Event()
    write = ticklog.TickLog._write_tick

    def slow(self, *a):
        entered.set()
        release.wait(3)
        return write(self, *a)

    monkeypatch.setattr(ticklog.TickLog, "_write_tick", slow)
    log = ticklog.TickLog(str(tmp_path / "t.mcap"), queue_ticks=2)
    deadline = time.monotonic() + 3
    while not log._queue.empty():  # the writer has taken log_start
        assert time.monotonic() < deadline
        time.sleep(0.005)
    log.record("start", reading_at(0.0), False, sent=0.0, arrived=0.0)
    assert entered.wait(3)  # the writer holds this tick; two more fit the queue
    for k in range(1, 5):
        log.record("learner", reading_at(0.02 * k), False, sent=0.02 * k, arrived=0.02 * k,
                   applied=(1, 0))
    assert (log.ticks, log.dropped) == (5, 2)
    release.set()
    deadline = time.monotonic() + 3
    while not log._queue.empty():  # the writer catches up (so the close event fits)
        assert time.monotonic() < deadline
        time.sleep(0.005)
    log.close()
    assert len(ticklog.read_log(log.path)) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"warning: the tick log {log.path} dropped 2 ticks (the disk was too slow)"]


def test_attach_records_the_run_in_the_file(tmp_path):
    import datetime
    import json
    from dataclasses import asdict
    cfg = EnvConfig(wall_radius=3.5)
    env = envs.make(cfg, residual=True, base=BackOut())
    log = ticklog.attach(env, str(tmp_path), "run", script="x")
    assert env.unwrapped.tick_log is log and log.path == str(tmp_path / "run-000.mcap")
    env.close()
    from mcap.reader import make_reader  # (no ticks were recorded: read_log would refuse)
    with open(log.path, "rb") as f:
        (m,) = [x.metadata for x in make_reader(f).iter_metadata() if x.name == "run"]
    started = datetime.datetime.fromisoformat(m["started_utc"])
    assert started.utcoffset() == datetime.timedelta(0)
    assert abs((datetime.datetime.now(datetime.timezone.utc) - started).total_seconds()) < 60
    assert (m["car"], m["residual"], m["script"]) == ("SimCar", "True", "x")
    assert json.loads(m["env_config"]) == json.loads(json.dumps(asdict(cfg)))


def test_a_log_attached_mid_run_counts_episodes_from_its_first_resume(tmp_path):
    log = ticklog.TickLog(str(tmp_path / "t.mcap"))
    log.record("resume", reading_at(0.0), False, sent=0.0, arrived=0.0)  # a new episode
    log.record("start", reading_at(0.02), False, sent=0.02, arrived=0.02)  # and another
    log.record("learner", reading_at(0.04), False, sent=0.03, arrived=0.04, applied=(1, 0))
    log.close()
    assert ticklog.read_log(log.path).episode.tolist() == [1, 2, 2]
    env = envs.make(EnvConfig(), base=BackOut())
    assert ticklog.attach(env, str(tmp_path)).path == str(tmp_path / "ticks-000.mcap")
    env.close()


def test_the_next_log_path_skips_every_existing_file(tmp_path):
    for n in (0, 1):
        (tmp_path / f"ticks-00{n}.mcap").write_bytes(b"")
    assert ticklog.next_log_path(str(tmp_path)) == str(tmp_path / "ticks-002.mcap")
    assert ticklog.next_log_path(str(tmp_path), "other") == str(tmp_path / "other-000.mcap")


def test_read_log_says_where_and_why_it_stops(tmp_path):
    import time
    why = "it ends mid-record (the run was killed?)"
    empty_open = ticklog.TickLog(str(tmp_path / "none.mcap"))  # log_start only, still open
    log = ticklog.TickLog(str(tmp_path / "open.mcap"))
    log.record("start", reading_at(0.0), False, sent=0.0, arrived=0.0)
    log.record("learner", reading_at(0.02), False, sent=0.01, arrived=0.02, applied=(1, 0),
               terminated=True, episode_step=1)
    deadline = time.monotonic() + 3
    while True:
        try:
            run = ticklog.read_log(log.path)
            break
        except ticklog.LogError:
            assert time.monotonic() < deadline
            time.sleep(0.02)
    size = os.path.getsize(log.path)
    assert len(run) == 2 and not run.complete
    assert run.problem == f"{log.path} stops at byte {size}: {why}"
    data = open(log.path, "rb").read()
    cut = tmp_path / "cut.mcap"  # cut inside a record: the reader's own error, by type
    cut.write_bytes(data[:-7])
    run = ticklog.read_log(str(cut))
    assert len(run) == 2 and run.problem.startswith(f"{cut} stops at byte ")
    assert run.problem.endswith(": error: unpack requires a buffer of 8 bytes")
    magic = tmp_path / "magic.mcap"  # nothing but the magic: nothing to read
    magic.write_bytes(data[:8])
    with pytest.raises(ticklog.LogError) as e:
        ticklog.read_log(str(magic))
    assert str(e.value) == f"{magic}: cannot be read, {why}"
    with pytest.raises(ticklog.LogError) as e:  # only the log_start event: no tick
        ticklog.read_log(empty_open.path)
    assert str(e.value) == (f"{empty_open.path}: holds no whole tick ({empty_open.path} stops "
                            f"at byte {os.path.getsize(empty_open.path)}: {why})")
    empty_open.close()
    with pytest.raises(ticklog.LogError) as e:  # closed, complete, and still no tick
        ticklog.read_log(empty_open.path)
    assert str(e.value) == f"{empty_open.path}: holds no whole tick"
    log.close()
    from mcap.reader import make_reader
    with open(log.path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    bad = bytearray(open(log.path, "rb").read())
    bad[chunk.chunk_start_offset + 60] ^= 0x01  # inside the first chunk's compressed records
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(bad))
    with pytest.raises(ticklog.LogError, match=r"broken.mcap: cannot be read, ZstdError: "):
        ticklog.read_log(str(broken))


def test_scans_read_back_as_float32_with_no_return_as_nan(tmp_path):
    scan = np.linspace(0.1, 30.0, 1081)
    scan[[0, 500, 1080]] = np.nan  # no return (the LaserScan holds +inf there)
    log = ticklog.TickLog(str(tmp_path / "t.mcap"))
    log.record("start", envs.Reading(speed=0.0, steering=0.0, yaw_rate=0.0, accel_x=0.0,
                                     accel_y=0.0, scan=scan, stamp=0.0), False, 0.0, 0.0)
    log.close()
    assert ticklog.read_log(log.path).scan is None  # only when asked for
    run = ticklog.read_log(log.path, scans=True)
    assert run.scan.dtype == np.float32 and run.scan.shape == (1, 1081)
    np.testing.assert_array_equal(run.scan[0], scan.astype(np.float32))
    assert np.isnan(run.scan[0, [0, 500, 1080]]).all() and np.isfinite(run.scan[0, 1:500]).all()
    assert run.path == log.path and run.tick.dtype == np.int64
