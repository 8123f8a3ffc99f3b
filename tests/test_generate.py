"""``hoi-generate``: a tiny trained checkpoint in a SAMP scene and through a revolving door writes
npz + mp4 + png; bad input is one message and exit 2."""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from hoi_controller.cli_generate import app, run_generate
from mob_builder.corpora.amass import AmassAdapter
from mob_builder.grid import VoxelGrid
from mob_builder.scene import Scene, StaticScene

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
    from mob_builder.scene_mesh import clean_scene_mesh, load_mesh, voxelize_mesh

    mesh = clean_scene_mesh(load_mesh(shared / "data/scenes/samp/StraightChairs_243ab0d808fae5b76f1d1c49624bcfed.obj"))
    mesh.apply_translation([1.0, 0.5, 0.0])
    volume = floor_volume() | voxelize_mesh(mesh, GRID)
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


class RevolvingDoor(Scene):
    """Test door: three 0.36 m thick wings of radius 1.2 m about (1.4, 0), turning 15 deg/s."""

    dynamic, unit, name = True, UNIT, "door"

    def __init__(self) -> None:
        self.cache: dict[float, tuple] = {}

    def grid_at(self, t=0.0):
        key = round(t, 6)
        if key not in self.cache:
            x0, y0, z0 = GRID.origin
            x = x0 + (np.arange(GRID.shape[0]) + 0.5) * UNIT - 1.4
            y = y0 + (np.arange(GRID.shape[1]) + 0.5) * UNIT
            px, py = np.meshgrid(x, y, indexing="ij")
            wings = np.zeros(px.shape, bool)
            for k in range(3):
                a = math.radians(15.0 * t) + k * 2 * math.pi / 3
                along = px * math.cos(a) + py * math.sin(a)
                across = -px * math.sin(a) + py * math.cos(a)
                wings |= (along >= 0) & (along <= 1.2) & (np.abs(across) <= 0.18)
            volume = floor_volume()
            z = z0 + (np.arange(GRID.shape[2]) + 0.5) * UNIT
            volume |= wings[:, :, None] & ((z >= 0) & (z < 2.0))[None, None]
            self.cache[key] = (volume, GRID)
        return self.cache[key]

    def occupancy_at(self, t=0.0, device=None):
        volume, grid = self.grid_at(t)
        return StaticScene(volume, grid).occupancy_at(t, device)


def test_generate_through_a_moving_door_renders_the_door_as_it_turns(tiny_checkpoint, tmp_path):
    door = RevolvingDoor()
    summary = run_generate(tiny_checkpoint, door, tmp_path / "door.npz", start="-1.2,0,0", waypoints="0,0;1.8,0",
                           seconds=0.2, video=tmp_path / "door.mp4", plot=tmp_path / "door.png",
                           video_size="160x120", device="cpu", progress=False)
    assert "video ->" in summary and (tmp_path / "door.png").is_file()
    assert {0.0, 0.1, 0.2} <= {round(t, 6) for t in door.cache}  # every step saw the door at its time
    frames = video_frames(tmp_path / "door.mp4")
    assert len(frames) == 7
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.5  # the scene moved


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
