"""The rollout engine: rigid invariance, scene changes, batching, goals, starts, output, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hoi_controller.config import load_config
from hoi_controller.data import load_stats
from hoi_controller.model import Controller
from hoi_controller.policy import PolicyError, load_policy
from hoi_controller.rollout import (
    RolloutEngine,
    RolloutError,
    standing_start,
    start_from_amass,
    start_from_sequence,
)
from hoi_controller.train import CHECKPOINT_VERSION
from hoi_controller.trajectory import write_motion
from mob_builder.canonical.features import FEATURE_LAYOUT_VERSION
from mob_builder.grid import VoxelGrid
from mob_builder.rotations import rotation_about_z
from mob_builder.scene import Scene, StaticScene
from mob_builder.store.reader import MobStore

UNIT = 0.04
HALF = 2.0  # the test rooms span [-2, 2] m in x and y: a grid that a quarter turn about z maps onto itself
HEIGHT = 2.4


def save_policy(path, stats, **model):
    """A checkpoint of a freshly initialised tiny controller (what the engine needs; training is
    not what these tests are about) in hoi-train's layout."""
    config = load_config(None, [f"model.{k}={v}" for k, v in model.items()], preset="tiny")
    torch.manual_seed(0)
    controller = Controller(config.model, stats)
    torch.save({"checkpoint_version": CHECKPOINT_VERSION, "step": 0, "model": controller.state_dict(),
                "optimizer": {}, "scheduler": {}, "loader": {}, "rng": {}, "config": config.to_dict(),
                "feature_layout_version": FEATURE_LAYOUT_VERSION, "stats": stats}, path)
    return path


@pytest.fixture(scope="module")
def policy(demo_store, tmp_path_factory):
    return load_policy(save_policy(tmp_path_factory.mktemp("policy") / "tiny.pt", load_stats([str(demo_store)])))


def room(boxes=(), angle_quarters: int = 0, shift=(0.0, 0.0), name="room") -> StaticScene:
    """A 4 x 4 x 2.4 m room (floor solid below z = 0) holding axis-aligned ``boxes`` ((lo, hi) m),
    the whole world turned by ``angle_quarters`` quarter turns about z, then shifted by ``shift``."""
    n, nz = round(2 * HALF / UNIT), round(HEIGHT / UNIT)
    ticks = -HALF + (np.arange(n) + 0.5) * UNIT
    x, y = np.meshgrid(ticks, ticks, indexing="ij")
    z = -2 * UNIT + (np.arange(nz) + 0.5) * UNIT
    back = rotation_about_z(-angle_quarters * np.pi / 2)[:2, :2]  # world -> the unturned room
    u = back[0, 0] * x + back[0, 1] * y
    v = back[1, 0] * x + back[1, 1] * y
    solid = np.zeros((n, n, nz), bool)
    solid[:, :, z < 0] = True
    for lo, hi in boxes:
        inside = (u >= lo[0]) & (u < hi[0]) & (v >= lo[1]) & (v < hi[1])
        solid |= inside[:, :, None] & ((z >= lo[2]) & (z < hi[2]))[None, None]
    origin = (-HALF + shift[0], -HALF + shift[1], -2 * UNIT)
    return StaticScene(solid, VoxelGrid(origin, UNIT, solid.shape), name)


PILLAR = ((0.9, 0.3, 0.0), (1.3, 0.7, 1.8))


def test_rigid_invariance_of_a_rollout(policy):
    """Scene, start and goal turned a quarter turn about z and moved give the same motion turned and moved."""
    shift = (0.4, -0.8)
    runs = []
    for quarters, offset in ((0, (0.0, 0.0)), (1, shift)):
        rot = rotation_about_z(quarters * np.pi / 2)
        move = np.array([offset[0], offset[1], 0.0])
        engine = RolloutEngine(policy, seed=3, noise_scale=0.0)
        start = standing_start([-0.5, -0.2, 0.0], 0.3).moved(quarters * np.pi / 2, move)
        ids = engine.add_agents(start, room([PILLAR], quarters, offset))
        goal = np.array([[1.5, 0.9, 0.9], [1.5, 1.1, 1.0], [1.5, 0.7, 1.0], [1.6, 1.0, 0.05], [1.6, 0.8, 0.05]])
        engine.set_goal(ids, (goal @ rot.T + move)[None], np.array([[True, False, False, True, True]]))
        runs.append((engine.run(1.0, progress=False), rot, move))
    (a, _, _), (b, rot, move) = runs
    assert np.abs(a.joints[0, -1] - a.joints[0, 0]).max() > 0.01  # it moved
    expected = a.joints @ rot.T.astype(np.float32) + move.astype(np.float32)
    np.testing.assert_allclose(b.joints, expected, atol=1e-4)
    np.testing.assert_allclose(b.goal_distance, a.goal_distance, atol=1e-4)
    np.testing.assert_array_equal(b.penetration, a.penetration)


class WallAt(Scene):
    """An empty room that gets a wall across +x at ``appears`` seconds (a dynamic scene)."""

    dynamic = True

    def __init__(self, appears: float) -> None:
        self.appears, self.unit, self.name = appears, UNIT, "wall"
        self.before, self.after = room(), room([((0.45, -1.0, 0.0), (0.6, 1.0, 2.0))])
        self.calls: list[float] = []

    def occupancy_at(self, t=0.0, device=None):
        self.calls.append(t)
        return (self.after if t >= self.appears - 1e-9 else self.before).occupancy_at(t, device)

    def grid_at(self, t=0.0):
        return (self.after if t >= self.appears - 1e-9 else self.before).grid_at(t)


def test_a_wall_appearing_at_step_k_changes_only_the_steps_after_it(policy):
    k = 4
    runs = []
    for scene in (room(), WallAt(k / 10)):
        engine = RolloutEngine(policy, seed=1, noise_scale=1.0)
        ids = engine.add_agents(standing_start([0.0, 0.0, 0.0], 0.0), scene)
        engine.set_goal(ids, np.array([[[1.2, 0.0, 0.9]] + [[0.0, 0.0, 0.0]] * 4]), np.eye(5, dtype=bool)[:1])
        runs.append(engine.run(0.8, progress=False))
    free, walled = runs
    np.testing.assert_array_equal(walled.joints[:, :k + 1], free.joints[:, :k + 1])  # step k is the first to see it
    assert np.abs(walled.joints[:, k + 2:] - free.joints[:, k + 2:]).max() > 1e-4


def test_a_batch_steps_each_agent_as_if_alone(policy):
    scene_a, scene_b = room(), room([PILLAR], name="pillar")
    starts = [standing_start([-0.5, 0.0, 0.0], 0.0), standing_start([0.2, -0.6, 0.0], 1.2)]
    goal = np.array([[[1.0, 0.5, 0.9]] + [[0.0, 0.0, 0.0]] * 4])
    alone = []
    for start, scene in zip(starts, (scene_a, scene_b)):
        engine = RolloutEngine(policy, noise_scale=0.0)
        engine.set_goal(engine.add_agents(start, scene), goal, np.eye(5, dtype=bool)[:1])
        alone.append(engine.run(0.5, progress=False).joints[0])
    engine = RolloutEngine(policy, noise_scale=0.0, capacity=1)  # slots grow as agents come
    a = engine.add_agents(starts[0], scene_a)
    b = engine.add_agents(starts[1], scene_b)
    extra = engine.add_agents(standing_start([1.0, -1.0, 0.0], 2.0), scene_a)
    engine.remove_agents(extra)
    engine.set_goal(torch.cat([a, b]), np.repeat(goal, 2, axis=0), np.repeat(np.eye(5, dtype=bool)[:1], 2, axis=0))
    together = engine.run(0.5, progress=False)
    assert together.ids.tolist() == [0, 1]
    np.testing.assert_allclose(together.joints[0], alone[0], atol=1e-5)
    np.testing.assert_allclose(together.joints[1], alone[1], atol=1e-5)


def test_a_seed_fixes_the_motion_and_noise_changes_it(policy):
    def final(seed, scale):
        engine = RolloutEngine(policy, seed=seed, noise_scale=scale)
        engine.add_agents(standing_start(np.zeros((3, 3)), [0.0, 1.0, 2.0]), room())
        return engine.run(0.4, progress=False).joints

    np.testing.assert_array_equal(final(5, 1.0), final(5, 1.0))
    assert np.abs(final(5, 1.0) - final(6, 1.0)).max() > 1e-3
    np.testing.assert_array_equal(final(5, 0.0), final(6, 0.0))


def test_waypoints_advance_within_the_radius_and_the_last_one_holds(policy):
    engine = RolloutEngine(policy, noise_scale=0.0)
    ids = engine.add_agents(standing_start([0.0, 0.0, 0.0], 0.0), room())
    far = [1.5, 1.5, 0.0]
    engine.set_waypoints(ids, [[0.0, 0.0, 0.0], far], radius=0.5)  # the first one is where it stands
    step = engine.step()
    np.testing.assert_allclose(step.goal_world[0, 0].numpy(), [1.5, 1.5, engine.pelvis_height], atol=1e-6)
    assert not bool(step.reached[0])
    engine.set_waypoints(ids, [[0.0, 0.0, 0.0]], radius=0.5)
    step = engine.step()
    assert bool(step.reached[0])  # the last waypoint reached: it now holds where it is
    np.testing.assert_allclose(step.goal_world[0].numpy(), step.joints[0, [0, 20, 21, 10, 11]].numpy(), atol=1e-6)
    assert step.goal_mask[0].all()


def test_time_limit_stops_an_agent(policy):
    engine = RolloutEngine(policy)
    ids = engine.add_agents(standing_start(np.zeros((2, 3)), 0.0), room(), time_limit=0.2)
    later = engine.add_agents(standing_start([1.0, 1.0, 0.0], 0.0), room(), time_limit=0.3, start_time=1.0)
    trajectory = engine.run(0.5, progress=False)
    assert trajectory.done[:2, 2].all() and not trajectory.done[:2, 1].any()
    assert trajectory.done[2, 3] and not trajectory.done[2, 2]  # 0.3 s after its own start at scene time 1 s
    np.testing.assert_array_equal(trajectory.joints[:2, 2], trajectory.joints[:2, -1])  # done agents stand still
    assert np.abs(trajectory.t[:, -1] - np.array([0.2, 0.2, 1.3])).max() < 1e-9
    assert ids.tolist() == [0, 1] and later.tolist() == [2]


def test_starts_from_a_sequence_and_an_amass_file_reproduce_their_frames(demo_store, walk_path, policy):
    store = MobStore(str(demo_store))
    sid = str(store.table["sequence_id"][0])
    seq = store.read(*store.find(sid))
    start = start_from_sequence(store, sid, frame=9)
    np.testing.assert_allclose(start.joints[0].numpy(), seq.joints[9], atol=1e-6)
    np.testing.assert_allclose(start.earlier_joints[0].numpy(), seq.joints[3], atol=1e-6)
    engine = RolloutEngine(policy, noise_scale=0.0)
    engine.add_agents(start, StaticScene.from_store(store, sid))
    now = engine.current()
    np.testing.assert_allclose(now.joints[0].numpy(), seq.joints[9], atol=1e-5)
    amass = start_from_amass(walk_path, frame=30)
    assert amass.joints[0, :, 2].min() > -0.05 and 0.7 < float(amass.joints[0, 0, 2]) < 1.25  # above the floor
    step = float(torch.linalg.norm(amass.joints[0, 0, :2] - amass.prev_joints[0, 0, :2]))
    assert 0.05 < step < 0.25  # a walk: 0.5 to 2.5 m/s between 10 FPS steps


def test_output_at_30_fps_round_trips_through_the_amass_adapter(policy, tmp_path):
    from mob_builder.corpora.amass import AmassAdapter

    engine = RolloutEngine(policy)
    ids = engine.add_agents(standing_start([0.0, 0.0, 0.0], 0.5), room())
    trajectory = engine.run(0.5, progress=False)
    motion = trajectory.to_motion(int(ids[0]), fps=30)
    assert motion.num_frames == 3 * (trajectory.steps - 1) + 1
    np.testing.assert_allclose(motion.poses[::3, :22], trajectory.poses[0], atol=1e-5)
    np.testing.assert_allclose(motion.trans[::3], trajectory.trans[0], atol=1e-6)
    np.testing.assert_allclose(motion.trans[1], (2 * trajectory.trans[0, 0] + trajectory.trans[0, 1]) / 3, atol=1e-6)
    path = write_motion(tmp_path / "motion.npz", motion)
    (back,) = AmassAdapter().read(path, tmp_path)
    assert back.fps == 30 and back.poses.shape == (motion.num_frames, 52, 3)
    np.testing.assert_allclose(back.poses, motion.poses, atol=1e-5)
    np.testing.assert_allclose(back.trans, motion.trans, atol=1e-5)


def test_bad_input_is_refused_before_any_work(policy, tmp_path, shared):
    scene = room([PILLAR])
    engine = RolloutEngine(policy)
    with pytest.raises(RolloutError, match="inside solid"):
        engine.add_agents(standing_start([1.1, 0.5, 0.0], 0.0), scene)
    with pytest.raises(RolloutError, match="inside solid"):
        engine.add_agents(standing_start([5.0, 0.0, 0.0], 0.0), scene)  # outside the scene's volume
    assert len(engine) == 0
    with pytest.raises(ValueError, match="NaN"):
        standing_start([0.0, float("nan"), 0.0], 0.0)
    ids = engine.add_agents(standing_start([0.0, 0.0, 0.0], 0.0), scene)
    targets = np.zeros((1, 5, 3))
    with pytest.raises(RolloutError, match="outside its scene"):
        engine.set_goal(ids, targets + [3.0, 0.0, 0.9])
    targets[0, 2, 1] = np.nan
    with pytest.raises(RolloutError, match="NaN"):
        engine.set_goal(ids, targets)
    with pytest.raises(RolloutError, match="NaN"):
        engine.set_waypoints(ids, [[0.0, np.inf, 0.0]])
    with pytest.raises(RolloutError, match="unknown object 'Throne'.*StraightChairs"):
        engine.set_sit(ids, "Throne", shared / "data/scenes/samp")
    with pytest.raises(RolloutError, match="unknown agent ids"):
        engine.set_goal([7], np.zeros((5, 3)))
    not_a_checkpoint = tmp_path / "notes.pt"
    not_a_checkpoint.write_text("hello")
    with pytest.raises(PolicyError, match="notes.pt"):
        load_policy(not_a_checkpoint)


def test_sit_goal_from_a_samp_object_puts_the_root_on_its_seat(policy, shared):
    engine = RolloutEngine(policy)
    ids = engine.add_agents(standing_start([-1.0, -1.0, 0.0], 0.0), room())
    engine.set_sit(ids, "StraightChairs", shared / "data/scenes/samp", position=(0.5, 0.5, 0.0), yaw=np.pi / 2)
    now = engine.current()
    # the chair's YAML hip is (-0.004, -0.024, 0.396) in its frame; turned a quarter turn and moved
    np.testing.assert_allclose(now.goal_world[0, 0].numpy(), [0.5 + 0.0243, 0.5 - 0.0043, 0.3963], atol=1e-3)
    feet = now.goal_world[0, 3:].numpy().mean(axis=0)
    assert feet[0] > now.goal_world[0, 0, 0] + 0.3  # facing -y of the chair turned to +x
    assert now.goal_mask[0].tolist() == [True, False, False, True, True]



def test_torch_matrix_to_axis_angle_matches_numpy_at_every_angle():
    from mob_builder.canonical.geometry import matrix_to_axis_angle
    from mob_builder.rotations import axis_angle_to_matrix
    from mob_builder.rotations import matrix_to_axis_angle as numpy_version

    rng = np.random.default_rng(0)
    aa = rng.normal(size=(500, 3))
    aa[:3] = 0.0
    aa[3:6] = np.eye(3) * np.pi  # half turns about each axis
    aa[6] = [1e-9, 0.0, 0.0]
    matrices = axis_angle_to_matrix(aa)
    got = matrix_to_axis_angle(torch.as_tensor(matrices)).numpy()
    np.testing.assert_allclose(axis_angle_to_matrix(got), matrices, atol=1e-12)
    np.testing.assert_allclose(got[6:], numpy_version(matrices)[6:], atol=1e-9)


def test_the_policys_occupancy_rule_reaches_inference(demo_store, tmp_path):
    from mob_builder.canonical.features import frame_heading, frame_root
    from mob_builder.canonical.occupancy import canonical_occupancy

    scene = room([PILLAR])
    seen = {}
    for rule in ("intersect", "centre"):
        policy = load_policy(save_policy(tmp_path / f"{rule}.pt", load_stats([str(demo_store)]), occupancy_rule=rule))
        engine = RolloutEngine(policy, noise_scale=0.0)
        engine.add_agents(standing_start([0.4, 0.5, 0.0], 0.0), scene)
        frame = engine.frames
        engine.step()
        expected = canonical_occupancy(scene.occupancy_at(0.0), torch.zeros(1, dtype=torch.int64), frame_root(frame),
                                       frame_heading(frame), rule=rule)
        assert torch.equal(engine.last_occupancy, expected)
        seen[rule] = expected
    assert not torch.equal(seen["intersect"], seen["centre"])  # the rules differ at the pillar's edge


def test_a_scene_finer_than_the_lattice_allows_is_refused_by_name_and_unit(policy):
    engine = RolloutEngine(policy)
    fine = StaticScene(np.zeros((8, 8, 8), bool), VoxelGrid((0.0, 0.0, 0.0), 0.015, (8, 8, 8)), "fine-scan")
    with pytest.raises(RolloutError, match=r"'fine-scan' has 0\.015 m voxels"):
        engine.add_agents(standing_start([0.0, 0.0, 0.0], 0.0), fine)
    assert len(engine) == 0
    ids = engine.add_agents(standing_start([0.0, 0.0, 0.0], 0.0), room())
    with pytest.raises(RolloutError, match="fine-scan"):
        engine.set_scene(ids, fine)
    at_the_limit = StaticScene(np.zeros((4, 4, 4), bool), VoxelGrid((0.0, 0.0, 0.0), 0.02, (4, 4, 4)), "ok")
    engine.set_scene(ids, at_the_limit)  # 0.02 m: 4 test points per cell edge, accepted


def test_penetrated_voxels_counts_distinct_solid_voxels_per_body():
    """Per body, the number of distinct solid voxels its body points fall in (a set, counted in
    numpy here), for a body clear of solid, one inside a wall, and one standing past the edge (the
    world outside is solid, one voxel deep: points beyond it share the border voxel next to them)."""
    from hoi_controller.rollout import body_points, penetrated_voxels
    from mob_builder.canonical.volumes import SceneVolumes

    rng = np.random.default_rng(3)
    solid = np.zeros((50, 50, 30), bool)
    solid[30:, :, :] = True  # a wall filling x >= 1.2 m
    volumes = SceneVolumes.from_dense([solid], [[0.0, 0.0, 0.0]], [0.04])
    base = rng.uniform(-0.3, 0.3, (22, 3)) + [0.0, 0.0, 0.9]
    joints = torch.as_tensor(np.stack([base + [0.6, 1.0, 0.0], base + [1.25, 1.0, 0.0], base + [0.2, 1.95, 0.0]]))
    got = penetrated_voxels(volumes, torch.zeros(3, dtype=torch.int64), joints)
    points = body_points(joints).numpy()
    want = []
    for body in points:
        ijk = np.clip(np.floor(body / 0.04).astype(int), -1, solid.shape)
        inside = np.all((ijk >= 0) & (ijk < solid.shape), axis=1)
        hit = {tuple(v) for v, ok in zip(ijk, inside) if not ok or solid[tuple(v)]}
        want.append(len(hit))
    assert got.tolist() == want
    assert want[0] == 0 and want[1] > 0 and want[2] > 0
