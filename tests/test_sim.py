"""The simulated tabletop: rendering against hand-computed geometry, sensor realism, grasping, the expert."""

from __future__ import annotations

import numpy as np
import pytest

from rise_serve.client.sim.camera import NO_NOISE, VirtualCamera
from rise_serve.client.sim.expert import ScriptedExpert
from rise_serve.client.sim.scene import static_boxes
from rise_serve.client.sim.world import SimConfig, Tabletop


def _ray_plane_depth(base_from_camera: np.ndarray, k, u: int, v: int, plane_z: float) -> float:
    """z-depth at pixel (u, v) of the horizontal plane z = plane_z (base frame), by hand."""
    ray = base_from_camera[:3, :3] @ np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
    origin = base_from_camera[:3, 3]
    return (plane_z - origin[2]) / ray[2]  # the camera-frame ray has unit z, so t is the z-depth


def _pixel_of(base_from_camera: np.ndarray, k, point: np.ndarray) -> tuple[int, int]:
    p = np.linalg.inv(base_from_camera) @ np.append(point, 1.0)
    return round(k.fx * p[0] / p[2] + k.cx), round(k.fy * p[1] / p[2] + k.cy)


@pytest.fixture(scope="module")
def world() -> Tabletop:
    return Tabletop(SimConfig(), seed=5)


def test_camera_looks_at_its_target_without_roll():
    config = SimConfig()
    pose = config.base_from_camera
    k = Tabletop(config, 0).camera.model.intrinsics
    u, v = _pixel_of(pose, k, np.array(config.camera_target))
    assert (abs(u - k.cx) <= 1) and (abs(v - k.cy) <= 1)
    assert abs(pose[2, 0]) < 1e-12, "the image x axis stays horizontal"
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)


def test_block_top_centre_depth_matches_geometry(world):
    camera = VirtualCamera(world.camera.model, world.camera.base_from_camera, NO_NOISE)
    k = camera.model.intrinsics
    block = world.target
    top_z = block.position[2] + world.config.task.block_size / 2
    u, v = _pixel_of(camera.base_from_camera, k, block.position + np.array([0, 0, world.config.task.block_size / 2]))
    depth, colour = camera.render_clean(world.boxes(), static_boxes())
    expected = _ray_plane_depth(camera.base_from_camera, k, u, v, top_z)
    assert depth[v, u] == pytest.approx(expected, abs=2e-6)  # float32 depth buffer
    assert colour[v, u, 0] > 2 * colour[v, u, 1] and colour[v, u, 0] > 2 * colour[v, u, 2], "the red block is red"
    # a table pixel far from every block: the plane z = 0
    tu, tv = _pixel_of(camera.base_from_camera, k, np.array([0.76, 0.2, 0.0]))
    assert depth[tv, tu] == pytest.approx(_ray_plane_depth(camera.base_from_camera, k, tu, tv, 0.0), abs=2e-6)
    # the noisy frame agrees within the noise and millimetre quantisation
    frame = world.render()
    measured = frame.depth[v, u] * frame.depth_scale
    assert measured == 0 or abs(measured - expected) < 5 * 0.0012 * expected**2 + 0.001


def test_depth_holes_and_noise_resemble_a_realsense(world):
    """Real D4xx frames (../shared/data/rgbd) miss 0.2-2 % of pixels, in short runs beside depth edges."""
    clean, _ = world.camera.render_clean(world.boxes(), static_boxes())
    frames = [world.render() for _ in range(3)]
    holes = np.stack([f.depth == 0 for f in frames])
    assert 0.001 <= holes.mean() <= 0.03
    edges = np.zeros(clean.shape, dtype=bool)
    finite = np.where(np.isfinite(clean), clean, 1e3)
    edges[:, 1:] |= np.abs(np.diff(finite, axis=1)) > 0.015
    near_edge = edges.copy()
    for shift in range(1, 17):
        near_edge[:, :-shift] |= edges[:, shift:]
    assert holes[:, near_edge].sum() / holes.sum() >= 0.6, "most holes sit beside depth edges"
    # noise on a flat patch of table grows like sigma * z^2
    u, v = _pixel_of(world.camera.base_from_camera, world.camera.model.intrinsics, np.array([0.76, 0.2, 0.0]))
    patch = (slice(v - 4, v + 5), slice(u - 4, u + 5))
    residual = np.concatenate([f.depth[patch].astype(float) * f.depth_scale - clean[patch] for f in frames]).ravel()
    residual = residual[np.abs(residual) < 0.05]
    sigma = world.config.noise.sigma_at_1m * clean[v, u] ** 2
    assert 0.5 * sigma <= residual.std() <= 2.0 * sigma + 0.0004


def test_recorded_frame_back_projects_onto_the_block(world, tmp_path):
    """Official preprocessing (open3d) of a rendered frame, moved to the base frame by the official
    calibration files rise-sim writes, puts the red points where the red block is."""
    from rise_serve.client.sim.official_layout import default_calibration_pose, write_calibration
    from rise_serve.model.config import ProcessingConfig
    from rise_serve.model.preprocess import prepare_frame
    from rise_serve.protocol.calibration import load_official_calibration

    model = world.camera.model
    write_calibration(
        tmp_path, model.serial, world.camera.base_from_camera, model.intrinsics, *default_calibration_pose()
    )
    calibration = load_official_calibration(tmp_path, model.serial)
    np.testing.assert_allclose(calibration.base_from_camera, world.camera.base_from_camera, atol=1e-9)
    processing = ProcessingConfig()
    cloud = prepare_frame(world.render(), processing)
    rgb = cloud.feats[:, 3:] * np.asarray(processing.img_std) + np.asarray(processing.img_mean)
    red = (rgb[:, 0] > 0.45) & (rgb[:, 1] < 0.25) & (rgb[:, 2] < 0.25)
    points = cloud.feats[red, :3] @ calibration.base_from_camera[:3, :3].T + calibration.base_from_camera[:3, 3]
    block, half = world.target, world.config.task.block_size / 2
    assert len(points) > 20
    local = (points - block.position) @ block.rotation
    assert np.all(np.abs(local) <= half + 0.006), "every red point lies on the block (voxel averaging: 5 mm)"
    assert points[:, 2].max() == pytest.approx(block.position[2] + half, abs=0.004)


def _run_expert(world: Tabletop, dt: float = 0.1) -> bool:
    expert = ScriptedExpert(world)
    for step in range(int(world.config.task.episode_s / dt)):
        world.advance(step * dt)
        if world.success:
            return True
        world.arm.send(expert.command(step * dt))
    return False


def test_expert_succeeds_on_its_own():
    assert all(_run_expert(Tabletop(SimConfig(), seed)) for seed in range(8))


def test_spread_starts_turn_and_move_the_tool_but_keep_the_layout_and_the_expert_succeeds():
    from rise_serve.client.sim.record import spread_start
    from rise_serve.client.sim.scene import READY_POSITION
    from rise_serve.protocol.rotation import rotation_angle

    turns, offsets = [], []
    for seed in range(6):
        plain, spread = Tabletop(SimConfig(), seed), Tabletop(SimConfig(), seed)
        spread_start(spread, 0.06, 30.0, np.random.default_rng([seed, 2]))
        (p0, r0), (p1, r1) = plain.tcp(), spread.tcp()
        assert np.allclose(r1[:, 2], r0[:, 2]), "a turn about the vertical: the tool still points down"
        turns.append(np.degrees(rotation_angle(r0, r1)))
        offsets.append(p1 - p0)
        for a, b in zip(plain.blocks, spread.blocks, strict=True):
            assert np.array_equal(a.position, b.position) and np.array_equal(a.rotation, b.rotation)
        assert _run_expert(spread), f"the expert recovers from the spread start of seed {seed}"
    turns_deg, offsets_m = np.abs(np.array(turns)), np.abs(np.array(offsets))
    assert turns_deg.max() <= 30.0 and turns_deg.max() > 10.0
    assert offsets_m.max() <= 0.06 and offsets_m.max() > 0.02
    assert np.allclose(np.asarray(READY_POSITION), Tabletop(SimConfig(), 0).tcp()[0], atol=0.02)


def test_closing_beside_the_block_grasps_nothing_and_opening_drops_it():
    from rise_serve.client.actions import Command

    world = Tabletop(SimConfig(), seed=2)
    block = world.target

    def move(t: float, xyz, width: float) -> None:
        _, rotation = world.tcp()
        world.arm.send(
            Command("move", t, position=np.asarray(xyz, float), rotation=rotation, width=width, gripper_changed=True)
        )
        world.advance(t)

    beside = block.position + np.array([0.0, 0.06, -0.005])
    for i in range(1, 30):
        move(i * 0.1, beside, 0.0)
    assert world.held is None and world.opening == 0.0
    assert _run_expert(Tabletop(SimConfig(), seed=2))
    # a fresh episode: grasp with the expert, then open the fingers high above the table
    world = Tabletop(SimConfig(), seed=2)
    assert _run_expert(world) and world.held is world.target
    lifted = world.target.position.copy()
    position, rotation = world.tcp()
    world.arm.send(Command("move", 100.0, position=position, rotation=rotation, width=0.08, gripper_changed=True))
    world.advance(100.0)
    world.advance(101.0)
    assert world.held is None
    np.testing.assert_allclose(world.target.position, [lifted[0], lifted[1], world.config.task.block_size / 2])
