"""ROS 2 bags in and out (issue 36), checked with a library nobody here wrote: rosbags.

(a) A bag written by rosbags from simulator frames replays through `onboard --bag`: one
    TwistStamped per frame with its image's stamps, the actions equal to `onboard --frames`
    on the same frames (rgb8, bgr8 and png give the same pixels, hence the same actions;
    mono8, jpeg and frames of another size run too; `--goal` equals the default goal).
(b) `sim episode --bag` read back by rosbags: every topic, message count, stamp and value
    against the episode's JSON and PNG frames, and every message decodes with the message
    definitions the bag itself carries (what Foxglove and `ros2 bag` rely on).
(c) Bad inputs (unknown topic, wrong type, encoding, size, format, not a bag, an existing
    output) are errors that say so, never panics.

The binaries are the release build's (`cargo test --workspace --release` builds them, as the
README's test command does; `cargo build --release -p vs-cli` too)."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import vservo
from conftest import REPO, require

if sys.version_info < (3, 10):
    pytest.skip("rosbags needs Python >= 3.10", allow_module_level=True)
rosbags = require("rosbags")
cv2 = require("cv2")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import Reader, StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
TOPIC = "/front_camera/image"


def binary(name):
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    p = target / "release" / name
    if not p.is_file():
        msg = f"{p} is not built: cargo build --release -p vs-cli"
        if os.environ.get("VSERVO_REQUIRE_PYTHON") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return str(p)


def run(*args, ok=True):
    env = dict(os.environ)
    r = subprocess.run([str(a) for a in args], capture_output=True, text=True, env=env,
                       timeout=600)
    if ok:
        assert r.returncode == 0, f"{args} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
    return r


def step_ns(dt):
    """The bag's step: dt rounded to the microsecond, in ns (as `vs_cli::bag::step_ns`)."""
    return int(round(dt * 1e6)) * 1000


@pytest.fixture(scope="session")
def episode(tmp_path_factory):
    """A 100-step episode of the data policy: frames, JSON and its bag, written once."""
    d = tmp_path_factory.mktemp("bag-episode")
    out, bag = d / "frames", d / "episode-bag"
    run(binary("sim"), "episode", "--cars", "novel", "--seed", "1000007", "--policy",
        "datagen", "--out", out, "--bag", bag)
    log = json.loads((out / "episode.json").read_text())
    frames = [cv2.imread(str(out / f"frame_{t:03d}.png"))[:, :, ::-1].copy()
              for t in range(log["steps"] + 1)]
    return {"dir": out, "bag": bag, "log": log, "frames": frames}


@pytest.fixture(scope="session")
def servo_files(tiny_model, tmp_path_factory):
    """A pixel model and theta = 1 on disk: what `onboard --model --theta` loads."""
    d = tmp_path_factory.mktemp("bag-servo")
    tiny_model.save(str(d / "model.safetensors"))
    vservo.Theta.ones(tiny_model.n_cl).save(str(d / "theta.json"))
    return ["--model", d / "model.safetensors", "--theta", d / "theta.json"]


def stamps_for(n):
    """Wall-clock-like stamps, unlike the simulation's: 30 Hz from 1.7e9 s."""
    return [1_700_000_000 * 10**9 + k * 33_333_333 for k in range(n)]


def header(ns, frame="front_camera"):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
        frame_id=frame)


def image_msg(rgb, encoding, ns):
    h, w = rgb.shape[:2]
    if encoding == "rgb8":
        data = rgb
    elif encoding == "bgr8":
        data = rgb[:, :, ::-1]
    elif encoding == "mono8":
        data = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    else:  # any other encoding name, with rgb8's bytes
        data = rgb
    data = np.ascontiguousarray(data).reshape(-1)
    return T["sensor_msgs/msg/Image"](header=header(ns), height=h, width=w, encoding=encoding,
                                      is_bigendian=0, step=data.size // h, data=data)


def compressed_msg(rgb, fmt, ns):
    ext = ".jpg" if "jpeg" in fmt else ".png"
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb[:, :, ::-1]))
    assert ok
    return T["sensor_msgs/msg/CompressedImage"](header=header(ns), format=fmt,
                                                data=buf.reshape(-1).astype(np.uint8))


def write_bag(path, frames, make, topic=TOPIC):
    """A ROS 2 bag (MCAP) written by rosbags: one message per frame, logged at its stamp."""
    stamps = stamps_for(len(frames))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = None
        for f, ns in zip(frames, stamps):
            msg = make(f, ns)
            if conn is None:
                conn = w.add_connection(topic, msg.__msgtype__, typestore=TS)
            w.write(conn, ns, TS.serialize_cdr(msg, msg.__msgtype__))
    return stamps


def read_bag(path):
    """{topic: [(log time, message)]} and {topic: type}, read by rosbags."""
    out, types = {}, {}
    with Reader(path) as r:
        for c in r.connections:
            types[c.topic] = c.msgtype
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, TS.deserialize_cdr(raw, conn.msgtype)))
    return out, types


def ns_of(stamp):
    return stamp.sec * 10**9 + stamp.nanosec


def bounds_of(log):
    b = log["params"]["bounds"]
    return np.array(b["linear"] + [b["yaw_rate"]], np.float32)


def onboard(servo_files, tmp, source, *extra, ok=True):
    """`onboard` on `source` (flags); its actions (normalized) and its run."""
    actions = tmp / f"actions-{len(list(tmp.iterdir()))}.json"
    r = run(binary("onboard"), *servo_files, *source, "--quiet", "--actions-out", actions,
            *extra, ok=ok)
    if not ok:
        return None, r
    return np.array(json.loads(actions.read_text())["actions"], np.float32), r


# (a) -------------------------------------------------------------------------------------


def check_output_bag(out, stamps, actions, bounds):
    msgs, types = read_bag(out)
    assert types == {"/vservo/cmd_vel": "geometry_msgs/msg/TwistStamped"}
    cmds = msgs["/vservo/cmd_vel"]
    assert len(cmds) == len(stamps) == len(actions)
    for (t, m), ns, u in zip(cmds, stamps, actions):
        assert t == ns and ns_of(m.header.stamp) == ns
        assert m.header.frame_id == "base_link"
        a = u * bounds  # float32, as the binary denormalizes
        got = [m.twist.linear.x, m.twist.linear.y, m.twist.linear.z, m.twist.angular.z]
        assert np.array_equal(np.array(got, np.float32), a), (got, a)
        assert m.twist.angular.x == 0.0 and m.twist.angular.y == 0.0


def test_a_rosbags_bag_replays_with_the_actions_of_the_frame_folder(episode, servo_files,
                                                                    tmp_path):
    frames = episode["frames"]
    want, _ = onboard(servo_files, tmp_path, ["--frames", episode["dir"]])
    assert len(want) == len(frames) == 101
    bounds = bounds_of(episode["log"])
    for enc in ["rgb8", "bgr8"]:
        bag = tmp_path / f"in-{enc}"
        stamps = write_bag(bag, frames, lambda f, ns, e=enc: image_msg(f, e, ns))
        out = tmp_path / f"out-{enc}"
        got, r = onboard(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC,
                                                 "--out", out])
        assert np.array_equal(got, want), enc
        assert "frames/s end to end" in r.stderr
        check_output_bag(out, stamps, got, bounds)
    # PNG is lossless: the same pixels, the same actions.
    bag = tmp_path / "in-png"
    stamps = write_bag(bag, frames, lambda f, ns: compressed_msg(f, "png", ns))
    got, _ = onboard(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC, "--out",
                                             tmp_path / "out-png"])
    assert np.array_equal(got, want)
    check_output_bag(tmp_path / "out-png", stamps, got, bounds)
    # The goal from a file (here the first frame's) is the default goal.
    got, _ = onboard(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC, "--goal",
                                             episode["dir"] / "frame_000.png"])
    assert np.array_equal(got, want)


def test_a_onboard_reads_the_old_box_spelling_as_exact_and_says_so(episode, servo_files,
                                                                    tmp_path):
    src = ["--frames", episode["dir"]]
    want, r = onboard(servo_files, tmp_path, src, "--servo", "mode=exact,window=0.125")
    assert "note:" not in r.stderr
    got, r = onboard(servo_files, tmp_path, src, "--servo", "mode=box,window=0.125")
    assert np.array_equal(got, want)
    assert r.stderr.count('note: box mode "box" is read as "exact"') == 1, r.stderr


@pytest.mark.parametrize("kind", ["mono8", "jpeg", "bgr8-256px", "png-320x240"])
def test_a_other_encodings_and_sizes_replay(episode, servo_files, tmp_path, kind):
    frames = episode["frames"][:12]
    if kind == "mono8":
        make = lambda f, ns: image_msg(f, "mono8", ns)  # noqa: E731
    elif kind == "jpeg":
        make = lambda f, ns: compressed_msg(f, "bgr8; jpeg compressed bgr8", ns)  # noqa: E731
    elif kind == "bgr8-256px":
        make = lambda f, ns: image_msg(cv2.resize(f, (256, 256)), "bgr8", ns)  # noqa: E731
    else:
        make = lambda f, ns: compressed_msg(cv2.resize(f, (320, 240)), "png", ns)  # noqa: E731
    bag, out = tmp_path / "in", tmp_path / "out"
    stamps = write_bag(bag, frames, make)
    got, r = onboard(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC, "--out", out])
    assert got.shape == (12, 4) and np.isfinite(got).all()
    if "px" in kind or "x240" in kind:
        assert "resized to 128x128" in r.stderr
        assert ("stretched" in r.stderr) == (kind == "png-320x240")
    check_output_bag(out, stamps, got, bounds_of(episode["log"]))


def test_a_the_episode_bag_replays_like_its_frames(episode, servo_files, tmp_path):
    """`sim episode --bag` straight into `onboard --bag` (its default topic)."""
    want, _ = onboard(servo_files, tmp_path, ["--frames", episode["dir"]])
    got, _ = onboard(servo_files, tmp_path, ["--bag", episode["bag"], "--out", tmp_path / "o"])
    assert np.array_equal(got, want)
    dt = step_ns(episode["log"]["params"]["dt"])
    check_output_bag(tmp_path / "o", [k * dt for k in range(len(want))], got,
                     bounds_of(episode["log"]))


# (b) -------------------------------------------------------------------------------------


def f32(x):
    return np.array(x, np.float32)


def test_b_sim_episode_bag_reads_back_with_rosbags(episode):
    log, frames = episode["log"], episode["frames"]
    p, steps = log["params"], log["steps"]
    assert steps == 100 and len(log["log"]) == steps
    dt = step_ns(p["dt"])
    msgs, types = read_bag(episode["bag"])
    assert types == {
        "/camera/image_raw": "sensor_msgs/msg/Image",
        "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/vservo/cmd_vel": "geometry_msgs/msg/TwistStamped",
        "/quad/pose": "geometry_msgs/msg/PoseStamped",
        "/car/pose": "geometry_msgs/msg/PoseStamped",
    }
    counts = {k: len(v) for k, v in msgs.items()}
    assert counts == {"/camera/image_raw": steps + 1, "/camera/camera_info": steps + 1,
                      "/vservo/cmd_vel": steps, "/quad/pose": steps + 1, "/car/pose": steps + 1}
    # Stamps: frame t at t * dt (simulation time from 0), as episode.json records them.
    json_stamps = [log["reset"]["stamp_ns"]] + [s["stamp_ns"] for s in log["log"]]
    assert json_stamps == [t * dt for t in range(steps + 1)]
    for topic in ["/camera/image_raw", "/camera/camera_info", "/quad/pose", "/car/pose"]:
        assert [t for t, _ in msgs[topic]] == json_stamps, topic
        assert [ns_of(m.header.stamp) for _, m in msgs[topic]] == json_stamps, topic
    # Images: rgb8, the PNG frames' pixels.
    k = p["intrinsics"]
    for (_, m), f in zip(msgs["/camera/image_raw"], frames):
        assert (m.encoding, m.width, m.height, m.step) == ("rgb8", k["width"], k["height"],
                                                           3 * k["width"])
        assert m.header.frame_id == "camera_optical"
        assert np.array_equal(m.data.reshape(f.shape), f)
    # Camera info: the task's intrinsics, no distortion.
    for _, m in msgs["/camera/camera_info"]:
        fx, fy, cx, cy = (float(f32(k[n])) for n in ["fx", "fy", "cx", "cy"])
        assert (m.width, m.height) == (k["width"], k["height"])
        assert list(m.k) == [fx, 0, cx, 0, fy, cy, 0, 0, 1]
        assert list(m.p) == [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0]
        assert list(m.r) == [1, 0, 0, 0, 1, 0, 0, 0, 1]
        assert m.distortion_model == "plumb_bob" and not np.any(m.d)
    # Actions: the realized action of each step in m/s and rad/s, stamped with the frame it
    # was decided on (step t's action with frame t - 1's stamp).
    bounds = bounds_of(log)
    for (t, m), s in zip(msgs["/vservo/cmd_vel"], log["log"]):
        assert t == ns_of(m.header.stamp) == s["stamp_ns"] - dt
        assert m.header.frame_id == "base_link"
        got = f32([m.twist.linear.x, m.twist.linear.y, m.twist.linear.z, m.twist.angular.z])
        assert np.array_equal(got, f32(s["action"]) * bounds)
        assert m.twist.angular.x == 0.0 and m.twist.angular.y == 0.0
    assert np.abs(f32([s["action"] for s in log["log"]])).max() > 0.05  # the policy moved
    # Poses: the quad's body and the car in the world, as the JSON logs them.
    for topic, key in [("/quad/pose", "quad_pose"), ("/car/pose", "car_pose")]:
        want = [log["reset"][key]] + [s[key] for s in log["log"]]
        for (_, m), w in zip(msgs[topic], want):
            assert m.header.frame_id == "world"
            got = [m.pose.position.x, m.pose.position.y, m.pose.position.z, m.pose.orientation.x,
                   m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w]
            assert np.array_equal(f32(got), f32(w)), (topic, got, w)
            assert abs(np.linalg.norm(got[3:]) - 1) < 1e-5
    # The car drives on (1 m/s for 10 s) and the quad's body sits 15 m over the road.
    car = np.array([[m.pose.position.x, m.pose.position.y] for _, m in msgs["/car/pose"]])
    assert 5 < np.linalg.norm(np.diff(car, axis=0), axis=1).sum() < 15
    # The bag's own message definitions decode every message too (Foxglove, ros2 bag).
    n = 0
    with AnyReader([episode["bag"]]) as r:
        assert r.message_count == sum(counts.values())
        for conn, t, raw in r.messages():
            r.deserialize(raw, conn.msgtype)
            n += 1
    assert n == sum(counts.values())
    meta = (episode["bag"] / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "version: 5" in meta


def test_b_the_runs_strips_as_bags_replay_through_onboard(tmp_path):
    """`strip_bags = true`: each strip's episode is a bag like `sim episode --bag`'s, and the
    run's own servo replayed on it (`onboard --run`) gives back the actions it recorded."""
    from conftest import TINY_DATA, TINY_TASK, TINY_TRAIN
    cfg = {"features": "pixels", "servo": {"mode": "clip", "window": 0.125, "feedforward": 0.2},
           "methods": ["unweighted"], "n_test": 1, "parallel": 2, "strips": 1,
           "strip_bags": True, "task": TINY_TASK,
           "data": {k: TINY_DATA[k] for k in ("trajectories", "steps", "seed", "parallel")},
           "train": TINY_TRAIN}
    run_dir = tmp_path / "run"
    res = vservo.run_pipeline(cfg, out=str(run_dir), cache=str(tmp_path / "cache"),
                              progress=False)
    steps = TINY_TASK["horizon"]
    p = res["config"]["task"]
    dt = step_ns(p["dt"])
    bounds = np.array(p["bounds"]["linear"] + [p["bounds"]["yaw_rate"]], np.float32)
    for car_set in ["train", "novel"]:
        bag = run_dir / "strips" / f"unweighted-{car_set}-0"
        msgs, types = read_bag(bag)
        assert sorted(types) == ["/camera/camera_info", "/camera/image_raw", "/car/pose",
                                 "/quad/pose", "/vservo/cmd_vel"]
        n = len(msgs["/vservo/cmd_vel"])
        assert 1 <= n <= steps
        for topic in ["/camera/image_raw", "/camera/camera_info", "/quad/pose", "/car/pose"]:
            assert [t for t, _ in msgs[topic]] == [k * dt for k in range(n + 1)], topic
        assert [t for t, _ in msgs["/vservo/cmd_vel"]] == [k * dt for k in range(n)]
        # The car drives on, the quad follows 15 m over the road.
        car = np.array([[m.pose.position.x, m.pose.position.y] for _, m in msgs["/car/pose"]])
        assert np.linalg.norm(car[-1] - car[0]) > 0.5
        assert all(10 < m.pose.position.z < 20 for _, m in msgs["/quad/pose"])
        recorded = np.array([[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z,
                              m.twist.angular.z] for _, m in msgs["/vservo/cmd_vel"]],
                            np.float32) / bounds
        assert np.abs(recorded).max() > 0.01  # the servo moved
        # Replayed through the onboard loop: the same servo on the same frames (the bag's
        # first frame is the goal), the same actions but for the last frame's, which the
        # episode never applied.
        out = tmp_path / f"replay-{car_set}.json"
        run(binary("onboard"), "--run", run_dir, "--method", "unweighted", "--bag", bag,
            "--quiet", "--actions-out", out)
        replayed = np.array(json.loads(out.read_text())["actions"], np.float32)
        assert len(replayed) == n + 1
        np.testing.assert_allclose(replayed[:n], recorded, atol=1e-5)


# (c) -------------------------------------------------------------------------------------


def expect_error(servo_files, tmp_path, source, *needles):
    _, r = onboard(servo_files, tmp_path, source, ok=False)
    assert r.returncode != 0, r.stdout
    assert "panicked" not in r.stderr, r.stderr
    for n in needles:
        assert n in r.stderr, (n, r.stderr)


def test_c_bad_inputs_are_errors(episode, servo_files, tmp_path):
    frames = episode["frames"][:3]
    good = tmp_path / "good"
    write_bag(good, frames, lambda f, ns: image_msg(f, "rgb8", ns))
    # An unknown topic: the error lists the bag's topics.
    expect_error(servo_files, tmp_path, ["--bag", good, "--image-topic", "/nope"],
                 'no topic "/nope"', TOPIC)
    # The default topic of a bag that has another.
    expect_error(servo_files, tmp_path, ["--bag", good], "/camera/image_raw", TOPIC)
    # A topic of another type.
    expect_error(servo_files, tmp_path, ["--bag", episode["bag"], "--image-topic",
                                         "/vservo/cmd_vel"], "geometry_msgs/msg/TwistStamped",
                 "sensor_msgs/msg/Image")
    # An encoding it does not read.
    bag = tmp_path / "enc"
    write_bag(bag, frames, lambda f, ns: image_msg(f, "16UC1", ns))
    expect_error(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC], '"16UC1"',
                 "not supported", "rgb8, bgr8, mono8")
    # A size the data does not hold.
    def short(f, ns):
        m = image_msg(f, "rgb8", ns)
        m.data = m.data[: len(m.data) // 2]
        return m
    bag = tmp_path / "size"
    write_bag(bag, frames, short)
    expect_error(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC], "128x128",
                 "data is shorter")
    # A compressed format it does not read, and bytes that are no PNG.
    bag = tmp_path / "fmt"
    write_bag(bag, frames, lambda f, ns: compressed_msg(f, "tiff", ns))
    expect_error(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC], '"tiff"',
                 "jpeg, png")
    def garbage(f, ns):
        m = compressed_msg(f, "png", ns)
        m.data = np.arange(40, dtype=np.uint8)
        return m
    bag = tmp_path / "garbage"
    write_bag(bag, frames, garbage)
    expect_error(servo_files, tmp_path, ["--bag", bag, "--image-topic", TOPIC], "png")
    # Not a bag: a folder of frames, a file that is no MCAP, a path that does not exist.
    expect_error(servo_files, tmp_path, ["--bag", episode["dir"]], "not a ROS 2 bag",
                 "metadata.yaml")
    expect_error(servo_files, tmp_path, ["--bag", episode["dir"] / "episode.json"],
                 "not an MCAP file")
    expect_error(servo_files, tmp_path, ["--bag", tmp_path / "missing"], "missing")
    # An output that exists already, refused before the first frame.
    expect_error(servo_files, tmp_path, ["--bag", good, "--image-topic", TOPIC, "--out",
                                         episode["dir"]], "exists already")
    # Flags that do not go together.
    expect_error(servo_files, tmp_path, ["--frames", episode["dir"], "--out", tmp_path / "o"],
                 "goes with --bag")
    expect_error(servo_files, tmp_path, ["--bag", good, "--frames", episode["dir"]],
                 "exactly one of")
    # sim refuses to write over a bag.
    r = run(binary("sim"), "episode", "--out", tmp_path / "ep", "--bag", episode["bag"], ok=False)
    assert r.returncode != 0 and "exists already" in r.stderr and "panicked" not in r.stderr
