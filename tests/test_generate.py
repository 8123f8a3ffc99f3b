"""``hoi-generate``: a tiny trained checkpoint in a SAMP scene and through the revolving-door preset writes
npz + mp4 + png; bad input is one message and exit 2."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from hoi_controller.cli_generate import app, run_generate
from mob_builder.corpora.amass import AmassAdapter
from mob_builder.grid import VoxelGrid
from mob_builder.scene import StaticScene

UNIT = 0.04
GRID = VoxelGrid((-2.0, -2.0, -0.08), UNIT, (100, 100, 57))  # 4 x 4 m, up to 2.2 m, floor solid below z = 0


def floor_volume() -> np.ndarray:
    z = GRID.origin[2] + (np.arange(GRID.shape[2]) + 0.5) * UNIT
    volume = np.zeros(GRID.shape, bool)
    volume[:, :, z < 0] = True
    return volume


@pytest.fixture(scope="module")
def chair_scene(shared, tmp_path_factory):
    """A SAMP straight chair standing at (1, 0.5) on the floor of a 4 x 4 m room, saved as a scene file."""
    from mob_builder.scene.mesh import clean_mesh, load_mesh
    from mob_builder.scene.voxels import voxelize_mesh

    mesh = clean_mesh(load_mesh(shared / "data/scenes/samp/StraightChairs_243ab0d808fae5b76f1d1c49624bcfed.obj"))
    volume = floor_volume() | voxelize_mesh(mesh.transformed(translation=[1.0, 0.5, 0.0]), GRID)
    return StaticScene(volume, GRID, "chair").save(tmp_path_factory.mktemp("scene") / "chair.npz")


def video_frames(path):
    import imageio.v2 as imageio

    reader = imageio.get_reader(str(path))
    frames = [f for f in reader]
    reader.close()
    return frames


def test_hoi_generate_sits_in_a_samp_scene_writing_npz_mp4_png(tiny_checkpoint, chair_scene, shared, tmp_path):
    out, video, plot = tmp_path / "sit.npz", tmp_path / "sit.mp4", tmp_path / "sit.png"
    result = CliRunner().invoke(app, [
        "--checkpoint", str(tiny_checkpoint), "--scene", str(chair_scene), "--start", "-1,-1,45",
        "--sit", "StraightChairs", "--objects", str(shared / "data/scenes/samp"), "--sit-at", "1,0.5",
        "--seconds", "0.2", "--out", str(out), "--video", str(video), "--plot", str(plot), "--video-size", "160x120",
        "--no-progress", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert "agent 0:" in result.output and "penetrated voxels per frame" in result.output
    with np.load(out) as data:
        arrays = {k: data[k] for k in data.files}
    assert arrays["poses"].shape == (7, 156) and float(arrays["mocap_framerate"]) == 30.0
    (back,) = AmassAdapter().read(out, tmp_path)
    np.testing.assert_allclose(back.poses.reshape(7, 156), arrays["poses"], atol=1e-5)
    np.testing.assert_allclose(back.trans, arrays["trans"], atol=1e-5)
    frames = video_frames(video)
    assert len(frames) == 7 and frames[0].shape == (120, 160, 3)
    assert frames[0].std() > 5  # a picture, not a blank
    assert plot.stat().st_size > 10_000


@pytest.fixture(scope="module")
def door():
    from mob_builder.scene import load_scene_source

    return load_scene_source("revolving-door")


def test_hoi_generate_through_the_revolving_door_preset(tiny_checkpoint, door, tmp_path):
    """What ``hoi-generate --scene revolving-door ...`` does (in-process, the preset built once per module)."""
    out, video, plot = tmp_path / "door.npz", tmp_path / "door.mp4", tmp_path / "door.png"
    summary = run_generate(tiny_checkpoint, door, out, start="0,-2.5,90", waypoints="0,-1;0,2.5", seconds=0.1,
                           video=video, plot=plot, video_size="160x120", device="cpu", progress=False)
    assert "video ->" in summary
    (back,) = AmassAdapter().read(out, tmp_path)
    with np.load(out) as data:
        np.testing.assert_allclose(back.poses.reshape(4, 156), data["poses"], atol=1e-5)
    frames = video_frames(video)
    assert len(frames) == 4 and frames[0].shape == (120, 160, 3)
    assert plot.stat().st_size > 10_000


def test_each_step_sees_the_revolving_door_posed_at_its_time(tiny_checkpoint, door):
    from hoi_controller.policy import load_policy
    from hoi_controller.rollout import RolloutEngine, standing_start
    from mob_builder.canonical.features import frame_heading, frame_root
    from mob_builder.canonical.occupancy import canonical_occupancy

    engine = RolloutEngine(load_policy(tiny_checkpoint), noise_scale=0.0)
    engine.add_agents(standing_start([[0.3, -1.9, 0.0], [-1.0, 1.2, 0.0]], [math.pi / 2, 0.0]), door)
    seen = []
    for k in range(4):
        frame = engine.frames
        engine.step()
        zero = torch.zeros(2, dtype=torch.int64)
        at_time = canonical_occupancy(door.occupancy_at(k / 10), zero, frame_root(frame), frame_heading(frame))
        torch.testing.assert_close(engine.last_occupancy, at_time, rtol=0, atol=0)
        seen.append(at_time)
    assert not torch.equal(seen[0], seen[3])  # the door turned in front of them (1.5 degrees a step)


@pytest.mark.parametrize("args, message", [
    (["--goal", "nan,0,0.9"], "--goal"),
    (["--sit", "Throne", "--objects", "{samp}"], "unknown object 'Throne'"),
    (["--goal", "9,0,0.9"], "outside its scene"),
    (["--start", "5,0,0"], "inside solid"),
])
def test_bad_input_is_one_message_and_exit_2(tiny_checkpoint, chair_scene, shared, tmp_path, args, message):
    args = [a.replace("{samp}", str(shared / "data/scenes/samp")) for a in args]
    result = CliRunner().invoke(app, ["--checkpoint", str(tiny_checkpoint), "--scene", str(chair_scene),
                                      "--out", str(tmp_path / "m.npz"), "--seconds", "0.2", "--no-progress", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert not (tmp_path / "m.npz").exists()


def test_a_file_that_is_not_a_checkpoint_is_refused_by_name(chair_scene, tmp_path):
    bogus = tmp_path / "weights.pt"
    bogus.write_bytes(b"\x80\x04not a checkpoint")
    result = CliRunner().invoke(app, ["--checkpoint", str(bogus), "--scene", str(chair_scene),
                                      "--out", str(tmp_path / "m.npz"), "--no-progress"])
    assert result.exit_code == 2 and "weights.pt" in result.output
