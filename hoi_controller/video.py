"""Headless video of a generated motion: the shaded mannequin body in its scene, 30 FPS mp4.

Rendering is pyrender through EGL (Mesa's software EGL when there is no GPU: no display
needed; ``PYOPENGL_PLATFORM`` may choose otherwise), encoding is imageio-ffmpeg (H.264, its
own ffmpeg binary). Both are the ``video`` extra; the Mesa EGL libraries are Debian packages
(``make system-deps``). The body is the embedded mannequin posed from the motion
(:class:`~mob_builder.body.mannequin_body.MannequinBody`); the scene is the surface of its
solid voxels up to :data:`SCENE_TOP` m (re-made each frame for a dynamic scene); the goal's
given joints are red spheres; the camera follows the root from behind and above at a fixed
world offset.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mob_builder.errors import MobError
from mob_builder.motion import MotionSequence

SCENE_TOP = 2.2  # m: solid voxels above this are not drawn (ceilings would hide the body)
SCENE_REACH = 3.0  # m: only the scene within this horizontal distance of the path's box is drawn
CAMERA_OFFSET = np.array([-2.6, -2.6, 2.0])  # m from the root
#: corners (index i*4 + j*2 + k of the unit cube) of the face on each side of a voxel, as a loop
FACES = {(0, 0): (0, 1, 3, 2), (0, 1): (4, 6, 7, 5), (1, 0): (0, 4, 5, 1), (1, 1): (2, 3, 7, 6),
         (2, 0): (0, 2, 6, 4), (2, 1): (1, 5, 7, 3)}


class VideoError(MobError, RuntimeError):
    """The video cannot be made (no renderer or encoder installed, no EGL)."""


def voxel_surface(volume: np.ndarray, origin, unit: float, top: float = SCENE_TOP) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [V, 3] m, faces [F, 3])`` of the faces between solid and free voxels of ``volume``
    (faces on the volume's border are left out: outside is the edge of the world, not a wall)."""
    origin = np.asarray(origin, dtype=np.float64)
    z = origin[2] + (np.arange(volume.shape[2]) + 0.5) * unit
    solid = volume & (z <= top)[None, None, :]
    verts, faces = [], []
    corner = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
    for axis in range(3):
        for side in (0, 1):
            step = 1 if side else -1
            neighbour = np.roll(volume, -step, axis=axis)
            exposed = solid & ~neighbour
            edge = [slice(None)] * 3
            edge[axis] = -1 if side else 0
            exposed[tuple(edge)] = False
            ijk = np.argwhere(exposed)
            if not len(ijk):
                continue
            quad = FACES[(axis, side)]
            base = sum(len(v) for v in verts)
            corners = (ijk[:, None, :] + corner[list(quad)][None]) * unit + origin  # [n, 4, 3]
            verts.append(corners.reshape(-1, 3))
            idx = base + np.arange(len(ijk))[:, None] * 4
            faces.append(np.concatenate([idx + [0, 1, 2], idx + [0, 2, 3]], axis=1).reshape(-1, 3))
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(faces)


def _renderer_modules():
    if "PYOPENGL_PLATFORM" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["PYOPENGL_PLATFORM"] = "egl"
    try:
        import imageio.v2 as imageio
        import pyrender
        import trimesh
    except ImportError as exc:
        raise VideoError(f"video needs the 'video' extra (pip install 'mob-toolkit[video]'): {exc}") from None
    return pyrender, trimesh, imageio


def render_video(path: str | os.PathLike, motion: MotionSequence, scene, goals: np.ndarray | None = None,
                 size: tuple[int, int] = (480, 360), progress: bool = False) -> Path:
    """Write ``motion`` (30 FPS) in ``scene`` (a :class:`~mob_builder.scene.Scene`) as an mp4 at
    ``path``: ``size`` (width, height) pixels, one frame per motion frame. ``goals [T, G, 3]``: world
    points to mark in each frame (or ``[G, 3]`` for all)."""
    from tqdm import tqdm

    from hoi_controller.starts import mannequin

    pyrender, trimesh, imageio = _renderer_modules()
    body = mannequin()
    faces = body.faces(motion)
    frames = motion.num_frames
    world = pyrender.Scene(ambient_light=[0.35, 0.35, 0.35], bg_color=[0.93, 0.95, 1.0, 1.0])
    camera = world.add(pyrender.PerspectiveCamera(yfov=np.deg2rad(50.0), aspectRatio=size[0] / size[1]))
    light = world.add(pyrender.DirectionalLight(color=np.ones(3), intensity=3.5))
    wood = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.85, 0.65, 0.45, 1.0], metallicFactor=0.0,
                                              roughnessFactor=0.8)
    stone = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.6, 0.62, 0.66, 1.0], metallicFactor=0.0,
                                               roughnessFactor=0.9, doubleSided=True)
    red = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.9, 0.1, 0.1, 1.0], metallicFactor=0.0)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.06)
    try:
        renderer = pyrender.OffscreenRenderer(size[0], size[1])
    except Exception as exc:  # no EGL / GL context
        raise VideoError(f"no offscreen OpenGL context ({type(exc).__name__}: {exc}); install the Mesa EGL "
                         "libraries (make system-deps)") from None
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.mp4")
    writer = imageio.get_writer(str(tmp), fps=motion.fps, codec="libx264", quality=6, macro_block_size=8,
                                ffmpeg_log_level="error")
    roots = motion.trans + np.asarray(body.rest_pelvis(motion))  # pelvis = trans + J0
    reach = (roots[:, :2].min(0) - SCENE_REACH, roots[:, :2].max(0) + SCENE_REACH)
    scene_node, scene_time = None, None
    goal_nodes = []
    try:
        for start in tqdm(range(0, frames, 32), desc="video", unit="chunk", disable=not progress, leave=False):
            posed = body.pose(motion, start, min(start + 32, frames))
            for i in range(posed.vertices.shape[0]):
                f = start + i
                t = f / motion.fps
                if scene_node is None or (scene.dynamic and t != scene_time):
                    if scene_node is not None:
                        world.remove_node(scene_node)
                    volume, grid = scene.grid_at(t)
                    volume, origin = crop(np.asarray(volume, bool), grid, reach)
                    v, tri = voxel_surface(volume, origin, grid.unit)
                    if len(tri):
                        scene_node = world.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(v, tri, process=False),
                                                                          material=stone, smooth=False))
                    scene_time = t
                mesh = trimesh.Trimesh(posed.vertices[i], faces, process=False)
                body_node = world.add(pyrender.Mesh.from_trimesh(mesh, material=wood, smooth=True))
                for node in goal_nodes:
                    world.remove_node(node)
                goal_nodes = []
                if goals is not None:
                    points = goals[f] if np.ndim(goals) == 3 else goals
                    for p in np.asarray(points).reshape(-1, 3):
                        pose = np.eye(4)
                        pose[:3, 3] = p
                        goal_nodes.append(world.add(pyrender.Mesh.from_trimesh(sphere, material=red), pose=pose))
                root = posed.joints[i, 0].astype(np.float64)
                eye = root + CAMERA_OFFSET
                world.set_pose(camera, look_at(eye, root))
                world.set_pose(light, look_at(eye, root))
                color, _ = renderer.render(world)
                writer.append_data(color)
                world.remove_node(body_node)
    finally:
        writer.close()
        renderer.delete()
    os.replace(tmp, path)
    return path


def crop(volume: np.ndarray, grid, reach) -> tuple[np.ndarray, np.ndarray]:
    """The part of ``volume`` (on ``grid``) inside the horizontal box ``reach = (lo [2], hi [2])`` m,
    and its origin."""
    lo = np.clip(np.floor((np.asarray(reach[0]) - grid.origin[:2]) / grid.unit).astype(int), 0, volume.shape[:2])
    hi = np.clip(np.ceil((np.asarray(reach[1]) - grid.origin[:2]) / grid.unit).astype(int), 0, volume.shape[:2])
    origin = np.array([grid.origin[0] + lo[0] * grid.unit, grid.origin[1] + lo[1] * grid.unit, grid.origin[2]])
    return volume[lo[0]:hi[0], lo[1]:hi[1]], origin


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose ``[4, 4]`` (OpenGL: looks down its -z, y up) at ``eye`` looking at ``target``."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    right = right / np.linalg.norm(right)
    true_up = np.cross(right, forward)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, true_up, -forward, eye
    return pose
