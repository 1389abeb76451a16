"""Robot-side pieces in isolation: ensembling weights, calibration, late actions, safety, arms."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest

from rise_serve.client.actions import Command, Pose, Prediction, TimedAction, TimedChunk
from rise_serve.client.arm import FlexivArm, SimulatedArm
from rise_serve.client.config import ClientConfig
from rise_serve.client.connections import SharedConnection
from rise_serve.client.ensemble import available_modes, combine, ensembler
from rise_serve.client.execution import ChunkBuffer, timed_chunk
from rise_serve.client.safety import SafetyConfig, SafetyFilter
from rise_serve.client.timing import RoundTrips
from rise_serve.protocol.calibration import (
    OFFICIAL_INHAND_CAM_TCP,
    Calibration,
    CalibrationError,
    invert_rigid,
    load_calibration,
    load_official_calibration,
    tcp_pose_matrix,
)
from rise_serve.protocol.frames import RGBD, Intrinsics
from rise_serve.protocol.rotation import matrix_to_quaternion, matrix_to_rot6d, quaternion_to_matrix, rotation_angle
from rise_serve.protocol.wire import ActionChunk, InferRequest, decode_request, encode_request


def rot_z(angle: float) -> np.ndarray:
    return quaternion_to_matrix(np.array([math.cos(angle / 2), 0, 0, math.sin(angle / 2)]))


def prediction(age: float, position=(0.0, 0.0, 0.0), rotation=None, width=0.0, arrival=0.0, end=10.0) -> Prediction:
    return Prediction(
        position=np.asarray(position, float),
        rotation=np.eye(3) if rotation is None else rotation,
        width=width,
        age_steps=age,
        capture_time=-age,
        arrival_time=arrival,
        end_time=end,
    )


AGES = (8.0, 4.0, 0.0)  # oldest first, as the buffer hands them over


def weights(mode: str, **params) -> np.ndarray:
    return ensembler(mode, **params)([prediction(a) for a in AGES], 0.0)


def test_every_required_mode_is_registered():
    assert {"none", "new", "old", "avg", "rise-act", "act", "hato", "blend"} <= set(available_modes())
    with pytest.raises(ValueError, match="unknown ensembling mode"):
        ensembler("nope")


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        ("new", [0, 0, 1]),
        ("none", [0, 0, 1]),
        ("old", [1, 0, 0]),
        ("avg", [1 / 3, 1 / 3, 1 / 3]),
        # official RISE act: exp(-0.01 * age): newest heaviest
        ("rise-act", np.exp([-0.08, -0.04, 0.0]) / np.exp([-0.08, -0.04, 0.0]).sum()),
        # original ACT: exp(-0.01 * i), i = 0 the oldest: oldest heaviest
        ("act", np.exp([0.0, -0.04, -0.08]) / np.exp([0.0, -0.04, -0.08]).sum()),
        # HATO: 0.5 ** age
        ("hato", np.array([1 / 256, 1 / 16, 1.0]) / (1 / 256 + 1 / 16 + 1.0)),
    ],
)
def test_mode_weights_match_hand_computed_values(mode, expected):
    np.testing.assert_allclose(weights(mode), expected, atol=1e-12)


def test_weight_directions():
    assert weights("rise-act")[2] > weights("rise-act")[0], "rise-act favours the newest chunk"
    assert weights("act")[0] > weights("act")[2], "original ACT favours the oldest chunk"
    assert weights("hato")[2] > 0.9


@pytest.mark.parametrize(
    ("mode", "params", "says"),
    [
        ("rise-act", {"k": -0.5}, "k must be"),
        ("act", {"k": math.inf}, "k must be"),
        ("rise-act", {"k": "0.01"}, "k must be"),
        ("hato", {"tau": 0.0}, "tau must be"),  # every weight 0: a division by zero every tick
        ("hato", {"tau": -0.5}, "tau must be"),  # (-0.5) ** 1.5 is complex
        ("hato", {"tau": 2.0}, "tau must be"),
        ("rise-act", {"tau": 0.5}, "takes \\['k'\\]"),
        ("avg", {"k": 0.1}, "takes no parameters"),
    ],
)
def test_bad_ensembling_parameters_are_refused_when_configured(mode, params, says):
    with pytest.raises(ValueError, match=says):
        ensembler(mode, **params)
    with pytest.raises(ValueError, match=says):
        ClientConfig(ensemble=mode, ensemble_params=tuple(params.items()))


def test_strong_weighting_never_zeroes_every_weight():
    # old chunks only (ages 900-1000 steps, e.g. after a long stall): exp(-k * age) underflows to 0 for each
    old = [prediction(a) for a in (1000.0, 950.0, 900.0)]
    for mode, params in (("rise-act", {"k": 1.0}), ("hato", {"tau": 0.1}), ("act", {"k": 1.0})):
        w = ensembler(mode, **params)(old, 0.0)
        assert all(math.isfinite(x) for x in w) and sum(w) == pytest.approx(1.0), (mode, w)
    assert ensembler("rise-act", k=1.0)(old, 0.0)[2] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("deadline_ms", 0.0, "deadline_ms must be positive"),
        ("deadline_ms", -5.0, "deadline_ms must be positive"),
        ("robot_id", "", "robot_id must be"),
        ("robot_id", "bras-gauche-\u00e9", "robot_id must be"),  # not ASCII: HTTP headers would refuse it
        ("robot_id", "arm\n1", "robot_id must be"),
        ("robot_id", "r" * 97, "robot_id must be"),  # with the request id's suffix it would pass the wire's 128
        ("ensemble_params", (("k",),), "ensemble_params must be"),
    ],
)
def test_client_config_refuses_values_that_would_fail_every_request(field, value, says):
    with pytest.raises(ValueError, match=says):
        ClientConfig(**{field: value})


def test_the_longest_robot_id_still_makes_valid_request_ids():
    from rise_serve.client.config import MAX_ROBOT_ID_LENGTH
    from rise_serve.client.policy_client import PolicyClient
    from rise_serve.protocol.wire import MAX_ID_LENGTH

    robot_id = "r" * MAX_ROBOT_ID_LENGTH
    ClientConfig(robot_id=robot_id)
    client = PolicyClient(transport=None, robot_id=robot_id)  # type: ignore[arg-type]
    for _ in range(3):
        assert len(client.next_request_id()) <= MAX_ID_LENGTH


def test_blend_cross_fades_over_the_overlap():
    old = prediction(10.0, position=(0, 0, 0), arrival=-1.0, end=2.0)
    new = prediction(2.0, position=(1, 0, 0), arrival=1.0, end=4.0)
    fn = ensembler("blend")
    for t, expected_new in ((1.0, 0.0), (1.5, 0.5), (2.0, 1.0), (3.0, 1.0)):
        np.testing.assert_allclose(fn([old, new], t), [1 - expected_new, expected_new])
        assert combine(fn, [old, new], t).position[0] == pytest.approx(expected_new)


def test_rotations_are_averaged_on_so3():
    a, b = prediction(1.0, rotation=rot_z(0.6)), prediction(0.0, rotation=rot_z(-0.6))
    action = combine(ensembler("avg"), [a, b], 0.0)
    assert np.allclose(action.rotation, np.eye(3), atol=1e-12)
    # averaging the rot6d vectors instead would shrink them: the first row's norm would be cos(0.6)
    naive = (matrix_to_rot6d(rot_z(0.6)) + matrix_to_rot6d(rot_z(-0.6))) / 2
    assert np.linalg.norm(naive[:3]) == pytest.approx(math.cos(0.6))
    c = prediction(0.0, rotation=rot_z(0.9))
    mixed = np.array(combine(ensembler("rise-act"), [a, b, c], 0.0).rotation)
    assert np.allclose(mixed @ mixed.T, np.eye(3), atol=1e-12) and np.linalg.det(mixed) == pytest.approx(1.0)


# ------------------------------------------------------------------------- calibration


def random_rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(rng.standard_normal(4))
    out[:3, 3] = rng.uniform(-1, 1, 3)
    return out


def test_directions_round_trip(tmp_path):
    base_to_camera = random_rigid(0)
    np.save(tmp_path / "m.npy", base_to_camera)
    a = load_calibration(tmp_path / "m.npy", "base_to_camera")
    b = load_calibration(tmp_path / "m.npy", "camera_to_base")
    assert np.allclose(a.base_from_camera @ base_to_camera, np.eye(4))
    assert np.allclose(b.base_from_camera, base_to_camera)
    point_base = np.array([0.4, -0.1, 0.2])
    point_camera = base_to_camera[:3, :3] @ point_base + base_to_camera[:3, 3]
    back, _ = a.poses_to_base(point_camera[None], matrix_to_rot6d(np.eye(3))[None])
    assert np.allclose(back[0], point_base)
    with pytest.raises(CalibrationError, match="direction"):
        load_calibration(tmp_path / "m.npy")


def test_json_and_yaml_files(tmp_path):
    matrix = random_rigid(1)
    (tmp_path / "c.json").write_text(json.dumps({"matrix": matrix.tolist(), "direction": "camera_to_base"}))
    (tmp_path / "c.yaml").write_text(f"direction: base_to_camera\nmatrix: {json.dumps(matrix.tolist())}\n")
    assert np.allclose(load_calibration(tmp_path / "c.json").base_from_camera, matrix)
    assert np.allclose(load_calibration(tmp_path / "c.yaml").base_from_camera, invert_rigid(matrix))
    with pytest.raises(CalibrationError, match="expected"):
        load_calibration(tmp_path / "c.json", "base_to_camera")
    (tmp_path / "bad.json").write_text(json.dumps({"matrix": (2 * np.eye(4)).tolist(), "direction": "camera_to_base"}))
    with pytest.raises(CalibrationError, match="rigid"):
        load_calibration(tmp_path / "bad.json")


def official_folder(tmp_path, base_to_camera: np.ndarray, serial: str = "750612070851"):
    """An official calib folder consistent with `base_to_camera` (marker and TCP poses arbitrary)."""
    marker_in_base = random_rigid(7)
    tcp_in_base = random_rigid(8)
    quaternion = matrix_to_quaternion(tcp_in_base[:3, :3])
    inhand_camera_in_base = tcp_in_base @ invert_rigid(OFFICIAL_INHAND_CAM_TCP)
    extrinsics = {
        serial: base_to_camera @ marker_in_base,  # marker pose in the global camera
        "043322070878": invert_rigid(inhand_camera_in_base) @ marker_in_base,  # marker pose in the in-hand camera
    }
    np.save(tmp_path / "extrinsics.npy", extrinsics, allow_pickle=True)  # the official (pickled) layout
    np.save(tmp_path / "tcp.npy", np.concatenate([tcp_in_base[:3, 3], quaternion]))
    return serial


def test_official_folder_composition(tmp_path):
    base_to_camera = random_rigid(3)
    serial = official_folder(tmp_path, base_to_camera)
    calibration = load_official_calibration(tmp_path, serial)
    assert np.allclose(calibration.base_from_camera, invert_rigid(base_to_camera), atol=1e-9)
    with pytest.raises(CalibrationError, match="no extrinsics"):
        load_official_calibration(tmp_path, "000000000000")


class Sneaky:
    def __reduce__(self):
        return (print, ("pwned",))


def test_official_extrinsics_may_not_run_code(tmp_path):
    np.save(tmp_path / "extrinsics.npy", np.array({"x": Sneaky()}, dtype=object), allow_pickle=True)
    np.save(tmp_path / "tcp.npy", np.array([0, 0, 0, 1, 0, 0, 0.0]))
    with pytest.raises(CalibrationError, match="refusing"):
        load_official_calibration(tmp_path, "x")


def test_actions_to_base_round_trip():
    calibration = Calibration(base_from_camera=random_rigid(4))
    rng = np.random.default_rng(5)
    rotations = quaternion_to_matrix(rng.standard_normal((20, 4)))
    actions = np.concatenate(
        [rng.uniform(-0.4, 0.4, (20, 3)), matrix_to_rot6d(rotations), rng.uniform(0, 0.1, (20, 1))], 1
    )
    base = calibration.actions_to_base(actions)
    back = Calibration(base_from_camera=invert_rigid(calibration.base_from_camera)).actions_to_base(base)
    np.testing.assert_allclose(back, actions, atol=1e-9)
    assert np.array_equal(base[:, 9], actions[:, 9])


def test_tcp_offset_moves_along_the_tool_axis():
    offset = np.eye(4)
    offset[2, 3] = 0.1  # 10 cm along the tool z axis
    calibration = Calibration().with_tcp_offset(offset)
    position, _ = calibration.poses_to_base(np.zeros((1, 3)), matrix_to_rot6d(np.diag([1.0, -1.0, -1.0]))[None])
    assert np.allclose(position[0], [0, 0, -0.1])


# ------------------------------------------------------------------------- timing and safety


def chunk(capture: float, arrival: float, dt: float = 0.1, max_age_s: float | None = None) -> TimedChunk:
    actions = np.zeros((20, 10), np.float32)
    actions[:, 0] = np.arange(20) * 0.01
    actions[:, 3:9] = matrix_to_rot6d(np.eye(3))
    message = ActionChunk(request_id="r", model_id="m", actions=actions, layout=tuple("x" * 10))
    return timed_chunk(message, capture, arrival, dt, Calibration(), max_age_s=max_age_s)


def test_late_actions_are_dropped_on_arrival():
    buffer = ChunkBuffer()
    admission = buffer.add(chunk(capture=10.0, arrival=10.55), now=10.55)
    assert (admission.dropped, admission.kept) == (6, 14)  # due at 10.0 .. 10.5 had passed
    assert buffer.horizon(10.55) == pytest.approx(1.35)
    assert buffer.predictions(10.5) == [], "nothing before the reply arrived"
    # a tick after the arrival but before the next action (10.6) interpolates from the last late one
    assert buffer.predictions(10.56)[0].position[0] == pytest.approx(0.056)
    p = buffer.predictions(10.65)[0]
    assert p.position[0] == pytest.approx(0.065) and p.age_steps == pytest.approx(6.5)
    assert buffer.add(chunk(capture=0.0, arrival=5.0), now=5.0).kept == 0


def test_the_age_limit_follows_the_chunk_unless_set():
    derived = chunk(capture=10.0, arrival=10.3)
    assert derived.expires_at == pytest.approx(12.0), "20 actions of 0.1 s: usable for 2 s after the frame"
    assert derived.usable_until == pytest.approx(11.9), "so the last action (due at 11.9) is used"
    explicit = ChunkBuffer()
    explicit.add(chunk(capture=10.0, arrival=10.3, max_age_s=1.0), now=10.3)
    assert explicit.horizon(10.3) == pytest.approx(0.7), "an explicit limit cuts the horizon too"
    assert explicit.predictions(10.95) and explicit.predictions(11.05) == []


def action(position, rotation=None, width=0.05) -> TimedAction:
    return TimedAction(0.0, np.asarray(position, float), np.eye(3) if rotation is None else rotation, width, 1)


def test_safety_box_step_limits_and_gripper():
    safety = SafetyFilter(SafetyConfig())
    first = safety.apply(action([1.5, 0.0, 0.2]), None)
    assert first.is_move and first.clipped and first.position[0] == pytest.approx(0.798)
    second = safety.apply(action([0.5, 0.3, 0.2], rotation=rot_z(1.0), width=0.06), first)
    assert np.linalg.norm(second.position - first.position) == pytest.approx(0.03)
    assert rotation_angle(first.rotation, second.rotation) == pytest.approx(0.2)
    assert not second.gripper_changed and second.width == first.width, "1 cm is below the 2 cm threshold"
    third = safety.apply(action(second.position, rotation=second.rotation, width=0.09), second)
    assert third.gripper_changed and third.width == pytest.approx(0.09)
    bad = safety.apply(action([np.nan, 0, 0]), third)
    assert not bad.is_move and "non-finite" in bad.reason


def test_simulated_arm_respects_its_speed():
    arm = SimulatedArm(position=(0.5, 0.0, 0.2), max_speed_m_s=0.1)
    target = np.array([0.8, 0.0, 0.2])
    arm.send(Command(kind="move", time=0.0, position=target, rotation=arm.rotation, width=0.0))
    arm.send(Command(kind="move", time=0.5, position=target, rotation=arm.rotation, width=0.0))
    assert arm.current_pose()[0][0] == pytest.approx(0.55)
    assert len(arm.commands) == 2
    with pytest.raises(ValueError):
        arm.send(Command.hold(1.0, "test"))


def test_flexiv_adapter_emits_the_official_pose_format():
    poses, widths = [], []
    arm = FlexivArm(poses.append, widths.append, read_tcp_pose=lambda: [0.5, 0, 0.17, 0, 0, 1, 0])
    ready = tcp_pose_matrix([0.5, 0, 0.17, 0, 0, 1, 0])
    arm.send(
        Command(kind="move", time=0.0, position=ready[:3, 3], rotation=ready[:3, :3], width=0.04, gripper_changed=True)
    )
    np.testing.assert_allclose(poses[0], [0.5, 0, 0.17, 0, 0, 1, 0], atol=1e-12)
    assert widths == [0.04]
    position, rotation = arm.current_pose()
    assert np.allclose(rotation, ready[:3, :3]) and np.allclose(position, [0.5, 0, 0.17])


# ------------------------------------------------------------------------- frames and the wire


class RealSenseIntrinsics:
    """The attributes of a pyrealsense2.intrinsics object."""

    def __init__(self, fx=600.0, fy=601.0, ppx=320.0, ppy=240.0, width=640, height=480):
        self.fx, self.fy, self.ppx, self.ppy, self.width, self.height = fx, fy, ppx, ppy, width, height


COLOR, DEPTH = np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.uint16)


@pytest.mark.parametrize(
    "form",
    [
        Intrinsics(600.0, 601.0, 320.0, 240.0),
        (600, 601, 320, 240),
        [600.0, 601.0, 320.0, 240.0],
        np.array([600.0, 601.0, 320.0, 240.0], np.float32),
        [[600, 0, 320], [0, 601, 240], [0, 0, 1]],
        np.array([[600.0, 0, 320], [0, 601, 240], [0, 0, 1]]),
        [[600, 0, 320, 0], [0, 601, 240, 0], [0, 0, 1, 0]],  # the official eval's 3x4
        RealSenseIntrinsics(),
    ],
)
def test_rgbd_accepts_the_usual_intrinsics_forms(form):
    frame = RGBD(COLOR, DEPTH, form)
    assert frame.intrinsics == Intrinsics(600.0, 601.0, 320.0, 240.0)
    assert all(type(v) is float for v in frame.intrinsics.as_tuple())


@pytest.mark.parametrize(
    ("form", "message"),
    [
        ((600, 601, 320), "shape"),
        ({"fx": 600}, "type dict"),
        ("600 601 320 240", "type str"),
        ([[600, 0.5, 320], [0, 601, 240], [0, 0, 1]], "not a pinhole"),
        ([[600, 0, 320], [0, 601, 240], [0, 0, 2]], "not a pinhole"),
        ((600, 601, "cx", 240), "not numbers"),
        ((0, 601, 320, 240), "focal lengths must be positive"),
        (RealSenseIntrinsics(width=1280, height=720), "1280x720 stream but the image is 640x480"),
    ],
)
def test_rgbd_rejects_other_intrinsics_with_the_accepted_forms(form, message):
    with pytest.raises(ValueError, match=message) as info:
        RGBD(COLOR, DEPTH, form)
    if "stream" not in message and "positive" not in message:
        assert "pyrealsense2" in str(info.value) or "pinhole" in str(info.value)


def test_rgbd_rejects_non_arrays_and_non_numbers():
    with pytest.raises(ValueError, match="color must be a numpy array"):
        RGBD(COLOR.tolist(), DEPTH, (1, 1, 1, 1))
    with pytest.raises(ValueError, match="capture_time"):
        RGBD(COLOR, DEPTH, (1, 1, 1, 1), capture_time=None)
    with pytest.raises(ValueError, match="depth_scale"):
        RGBD(COLOR, DEPTH, (1, 1, 1, 1), depth_scale="0.001")


@pytest.mark.parametrize(("color", "depth"), [("raw", "raw"), ("jpeg", "png")])
def test_request_encoding_is_exactly_msgpack(color, depth):
    rng = np.random.default_rng(0)
    frame = RGBD(
        rng.integers(0, 255, (120, 160, 3), dtype=np.uint8),
        rng.integers(0, 4000, (120, 160), dtype=np.uint16),
        (100.0, 100.0, 80.0, 60.0),
        capture_time=12.5,
    )
    request = InferRequest("r-1", "robot", frame, seed=7, noise=np.zeros((20, 10), np.float32), deadline_ms=50.0)
    payload = encode_request(request, color, depth)
    # the reference: msgpack's own packing of the same message
    assert payload == msgpack.packb(msgpack.unpackb(payload), use_bin_type=True)
    back = decode_request(payload)
    assert back.frame.capture_time == 12.5 and back.seed == 7 and back.frame.intrinsics == frame.intrinsics
    if color == "raw":
        assert np.array_equal(back.frame.color, frame.color) and np.array_equal(back.frame.depth, frame.depth)


# ------------------------------------------------------------------------- timing helpers


def test_round_trip_p99_with_a_prior_until_five_are_measured():
    window = RoundTrips(window=50, prior_s=1.0)
    assert window.p99() == 1.0
    for value in (0.2, 0.3, 0.25, 0.2):
        window.add(value)
    assert window.p99() == 1.0, "four samples: the prior still bounds it from below"
    window.add(0.4)
    assert window.p99() == pytest.approx(0.4) and window.median() == pytest.approx(0.25)
    for value in np.linspace(0.1, 0.6, 100):
        window.add(float(value))
    assert len(window) == 50 and window.p99() == pytest.approx(0.6), "only the last 50 count"


def test_a_measured_pose_reference_commands_the_gripper():
    safety = SafetyFilter(SafetyConfig())
    here = Pose(np.array([0.5, 0.0, 0.2]), np.eye(3))
    command = safety.apply(action([0.5, 0.3, 0.2], width=0.04), here)
    assert np.linalg.norm(command.position - here.position) == pytest.approx(0.03)
    assert command.gripper_changed and command.width == pytest.approx(0.04), "unknown width: command it"
    with pytest.raises(ValueError, match="not a rotation"):
        Pose(np.zeros(3), 2 * np.eye(3))
    with pytest.raises(ValueError, match="hold"):
        safety.apply(action([0.5, 0.0, 0.2]), Command.hold(0.0, "x"))


class Closable:
    def __init__(self) -> None:
        self.closed = 0

    def close(self) -> None:
        self.closed += 1


def test_a_retired_connection_closes_after_its_last_request():
    made: list[Closable] = []
    shared = SharedConnection(lambda: made.append(Closable()) or made[-1])
    with shared.use() as first, shared.use() as second:
        assert first is second
        shared.retire(first)  # one request failed; the other is still out on the same connection
        with shared.use() as fresh:
            assert fresh is not first, "new requests get a new connection at once"
        assert first.closed == 0, "not closed under the request still using it"
    assert first.closed == 1 and fresh.closed == 0
    shared.close()
    assert fresh.closed == 1 and len(made) == 2


def test_a_fleet_attempt_as_long_as_the_request_is_refused():
    from rise_serve.client.fleet_config import FleetConfig

    with pytest.raises(ValueError, match="no other replica gets a turn"):
        ClientConfig(transport="fleet", endpoint="tcp/router:7447", fleet=FleetConfig(attempt_timeout_s=3.0))
    # the defaults leave a second replica a turn
    assert ClientConfig(transport="fleet", endpoint="tcp/router:7447").fleet.attempt_timeout_s < 3.0
