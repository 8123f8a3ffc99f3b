"""FLAG3D fixture: ``subset_smpl_param/M###P###A###R###.pkl`` as released (keys ``poses`` [T,72],
``shapes`` [1,10], ``Rh`` [T,3], ``Th`` [T,3], float32), one file written in joblib's format
(``joblib.dump``, as the release) and one as a plain pickle; the frames of the take beside it in
``subset_image/<SEQ>/``.

The reference is encoded in EasyMocap's convention (``verts = R(Rh) lbs(poses) + Th``): the
first take has a zero root slot (as EasyMocap writes), the second splits the global rotation
between ``Rh`` and ``poses[:, :3]``. The world is taken as z-up metres (see the adapter).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from mob_builder.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from tests.corpus_fixtures import CorpusFixture, Reference, posing_pelvis, walking_reference

FPS = 30.0


def references(rng: np.random.Generator) -> list[list[Reference]]:
    return [[walking_reference(rng, FPS, 30, "neutral", 10)], [walking_reference(rng, FPS, 20, "neutral", 10)]]


class _Wrapper:
    """Pickled as ``joblib.numpy_pickle.NumpyArrayWrapper`` (its state, joblib 1.2+)."""


class _JoblibPickler(pickle._Pickler):
    """What ``joblib.numpy_pickle.NumpyPickler`` writes: each array becomes a wrapper object,
    the frame is flushed, then one padding-length byte, padding to 16 bytes and the raw bytes."""

    def save_global(self, obj, name=None):
        if obj is not _Wrapper:
            return super().save_global(obj, name)
        if self.proto >= 4:
            self.save("joblib.numpy_pickle")
            self.save("NumpyArrayWrapper")
            self.write(pickle.STACK_GLOBAL)
        else:
            self.write(pickle.GLOBAL + b"joblib.numpy_pickle\nNumpyArrayWrapper\n")
        self.memoize(obj)

    def save(self, obj, save_persistent_id=True):
        if type(obj) is not np.ndarray:
            return super().save(obj, save_persistent_id)
        wrapper = _Wrapper()
        wrapper.__dict__.update(subclass=np.ndarray, shape=obj.shape, order="C", dtype=obj.dtype,
                                allow_mmap=True, numpy_array_alignment_bytes=16)
        super().save(wrapper, save_persistent_id)
        if self.proto >= 4:
            self.framer.commit_frame(force=True)
        handle = self._joblib_file
        padding = 16 - (handle.tell() + 1) % 16
        handle.write(padding.to_bytes(1, "little") + b"\xff" * padding)
        handle.write(np.ascontiguousarray(obj).tobytes("C"))


def joblib_dump(value: dict, path: Path, protocol: int = pickle.DEFAULT_PROTOCOL) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        pickler = _JoblibPickler(handle, protocol=protocol)
        pickler._joblib_file = handle
        pickler.dump(value)
    return path


def encode(ref: Reference, root_slot: np.ndarray | None = None, pelvis: np.ndarray | None = None) -> dict:
    """The reference in EasyMocap's Rh/Th convention (float32, as released).

    EasyMocap poses ``R(Rh) lbs(poses, shapes) + Th``: lbs leaves the pelvis at J0(shapes), so the
    posed pelvis is ``R(Rh) J0 + Th``, and it must be the reference's ``transl + J0``. ``pelvis``:
    J0 of the body at these betas (default: the default posing body's, :func:`posing_pelvis`)."""
    t = ref.num_frames
    j0 = posing_pelvis() if pelvis is None else np.asarray(pelvis, dtype=np.float64)
    orient = ref.orient_matrices()
    slot = np.zeros((t, 3)) if root_slot is None else np.broadcast_to(root_slot, (t, 3))
    rh_matrix = orient @ np.swapaxes(axis_angle_to_matrix(slot), -1, -2)
    th = ref.transl + j0 - rh_matrix @ j0
    poses = np.concatenate([slot, ref.body_pose.reshape(t, 63), np.zeros((t, 6))], axis=1)
    return {"poses": poses.astype(np.float32), "shapes": ref.betas[None].astype(np.float32),
            "Rh": matrix_to_axis_angle(rh_matrix).astype(np.float32), "Th": th.astype(np.float32)}


def _images(root: Path, seq: str, count: int) -> None:
    folder = root / "subset_image" / seq
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(count):
        (folder / f"{i:06d}.png").write_bytes(b"\x89PNG\r\n\x1a\n")


def write(root: Path, refs: list[list[Reference]]) -> list[Path]:
    a = joblib_dump(encode(refs[0][0]), root / "subset_smpl_param" / "M001P002A001R001.pkl")
    b = root / "subset_smpl_param" / "M001P003A017R002.pkl"
    with open(b, "wb") as handle:
        pickle.dump(encode(refs[1][0], np.array([0.1, -0.2, 0.05])), handle)
    _images(root, "M001P002A001R001", refs[0][0].num_frames)
    _images(root, "M001P003A017R002", refs[1][0].num_frames)
    return [a, b]


def _bad(root: Path, name: str, change) -> Path:
    data = encode(walking_reference(np.random.default_rng(7), FPS, 12, "neutral"))
    change(data)
    return joblib_dump(data, root / "subset_smpl_param" / name)


def _bad_missing_key(root: Path) -> Path:
    return _bad(root, "M002P001A001R001.pkl", lambda d: d.pop("Th"))


def _bad_shape(root: Path) -> Path:
    return _bad(root, "M002P001A002R001.pkl", lambda d: d.update(poses=d["poses"][:, :69]))


def _bad_truncated(root: Path) -> Path:
    path = _bad(root, "M002P001A003R001.pkl", lambda d: None)
    path.write_bytes(path.read_bytes()[:400])
    return path


BAD = {
    "missing_key": (_bad_missing_key, "missing key 'Th'"),
    "wrong_shape": (_bad_shape, "poses must have 72 values per frame"),
    "truncated": (_bad_truncated, "cannot read file"),
}


FIXTURE = CorpusFixture(
    corpus="flag3d",
    references=references,
    write=write,
    bad=BAD,
    check_hands=False,  # SMPL: no finger joints (the adapter poses flat hands)
    gender_stored=False,
)
