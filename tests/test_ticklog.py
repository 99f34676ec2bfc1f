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
    p = subprocess.run([sys.executable, os.path.join(REPO, "mppi.py"), "--log-ticks",
                        "--total-episodes", "2", "--env.max-episode-steps", "15",
                        "--num-samples", "64", "--env.base-samples", "64"], cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": REPO}, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "ticks-000.mcap"))
    run = ticklog.read_log(path)
    assert run.complete and run.metadata["script"] == "mppi"
    assert (run.phase == ticklog.PHASES.index("learner")).sum() == 30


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
