"""The embedded demo corpus: AMASS's exact file layout, deterministic, and physically plausible.

The corpus is written once per module by ``mob-builder demo-corpus DIR --n 24 --seed 0``
(about 7 s); every motion is then posed with the embedded mannequin on frames subsampled to
about 10 FPS.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mob_builder import demo
from mob_builder.conventions import BODY_JOINT_NAMES
from mob_builder.motion import MotionSequence, from_flat_poses
from pipeline.cli import app

J = {name: i for i, name in enumerate(BODY_JOINT_NAMES)}
MOTION_KEYS = {"poses", "trans", "betas", "gender", "dmpls"}
RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")
CHECK_FPS = 10.0


def load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {key: data[key] for key in data.files}


def kind_of(path: Path) -> str:
    return next(k for k in demo.KINDS if path.name.startswith(k + "_"))


def frame_rate(arrays: dict[str, np.ndarray]) -> float:
    return float(next(arrays[k] for k in RATE_KEYS if k in arrays))


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, list[Path]]:
    """The corpus root and its motion files (sorted), as the public command writes them."""
    root = tmp_path_factory.mktemp("demo24")
    result = CliRunner().invoke(app, ["demo-corpus", str(root), "--n", "24", "--seed", "0"])
    assert result.exit_code == 0, result.output
    return root, sorted(root.glob("*/*_poses.npz"))


@pytest.fixture(scope="module")
def posed(corpus, mannequin) -> dict[Path, dict[str, np.ndarray]]:
    """Per motion file: subsampled vertices' z range, joints, the time step and the kind."""
    body = mannequin
    out = {}
    for path in corpus[1]:
        arrays = load(path)
        fps = frame_rate(arrays)
        step = max(1, int(round(fps / CHECK_FPS)))
        poses, trans = arrays["poses"][::step], arrays["trans"][::step]
        seq = MotionSequence(poses=from_flat_poses(poses, "smplh", str(path)), trans=trans,
                             betas=arrays["betas"], gender=arrays["gender"], fps=fps / step,
                             family="smplh", source=str(path))
        frames = body.pose(seq, 0, seq.num_frames)
        vertices = frames.vertices
        z = vertices[..., 2]
        near = z - z.min(axis=1, keepdims=True) < 0.005  # vertices touching the floor
        contact_speed = []  # per step: median horizontal speed of vertices touching in both frames
        for k in range(len(z) - 1):
            both = np.nonzero(near[k] & near[k + 1])[0]
            if both.size:
                moved = vertices[k + 1, both, :2] - vertices[k, both, :2]
                contact_speed.append(np.median(np.linalg.norm(moved, axis=1)) * fps / step)
        out[path] = {
            "low": z.min(axis=1), "high": z.max(axis=1), "joints": frames.joints.astype(np.float64),
            "dt": step / fps, "kind": kind_of(path), "contact_speed": np.array(contact_speed),
            "vertices_finite": bool(np.isfinite(vertices).all()),
        }
    return out


def forward_vectors(joints: np.ndarray) -> np.ndarray:
    """Unit horizontal facing per frame: z x (right), right from hips and shoulders."""
    right = (joints[:, J["right_hip"]] - joints[:, J["left_hip"]]) + (
        joints[:, J["right_shoulder"]] - joints[:, J["left_shoulder"]])
    forward = np.cross([0.0, 0.0, 1.0], right)
    forward[:, 2] = 0.0
    return forward / np.linalg.norm(forward, axis=1, keepdims=True)


# --------------------------------------------------------------------------- file format


def test_layout_like_amass(corpus):
    root, paths = corpus
    assert len(paths) == 24
    assert all(p.is_file() and p.name.endswith("_poses.npz") for p in paths)
    subjects = sorted(p.name for p in root.iterdir() if p.is_dir())
    assert subjects == ["DemoSubject01", "DemoSubject02", "DemoSubject03", "DemoSubject04"]
    assert {p.parent.name for p in paths} == set(subjects)
    assert {kind_of(p) for p in paths} == set(demo.KINDS)
    assert len({p.name for p in paths}) == len(paths)  # unique names across subjects
    assert sorted(root.rglob("*.npz")) == sorted(paths + [root / s / "shape.npz" for s in subjects])


def test_motion_files_have_amass_keys_dtypes_shapes(corpus):
    rate_keys, genders, rates = set(), [], set()
    for path in corpus[1]:
        arrays = load(path)
        rate_key = [k for k in RATE_KEYS if k in arrays]
        assert len(rate_key) == 1, path
        rate_keys.add(rate_key[0])
        assert set(arrays) == MOTION_KEYS | {rate_key[0]}, path
        poses, trans = arrays["poses"], arrays["trans"]
        t = poses.shape[0]
        assert poses.dtype == np.float64 and poses.shape == (t, 156)
        assert trans.dtype == np.float64 and trans.shape == (t, 3)
        assert arrays["betas"].dtype == np.float64 and arrays["betas"].shape == (16,)
        assert arrays["dmpls"].dtype == np.float64 and arrays["dmpls"].shape == (t, 8)
        assert not arrays["dmpls"].any()
        rate = arrays[rate_key[0]]
        assert rate.dtype == np.float64 and rate.shape == ()
        rates.add(float(rate))
        assert 3.0 <= (t - 1) / float(rate) <= 8.0 + 1e-9, path
        gender = arrays["gender"]
        assert gender.shape == () and gender.dtype.kind in "US", path
        genders.append(gender.item())
        assert np.isfinite(poses).all() and np.isfinite(trans).all()
        # plausible values: axis-angle within pi, metres (not mm), a standing pelvis height
        assert np.linalg.norm(poses.reshape(t, 52, 3), axis=-1).max() <= np.pi + 1e-6
        assert np.abs(trans).max() < 20.0 and 0.3 < trans[0, 2] < 1.5
    assert rate_keys == set(RATE_KEYS)  # both AMASS spellings occur
    assert rates == set(demo.FRAME_RATES)
    assert b"male" in genders and any(isinstance(g, str) for g in genders)
    assert {g.decode() if isinstance(g, bytes) else g for g in genders} == {"male", "female"}


def test_shape_files_hold_only_betas_and_gender(corpus):
    root, paths = corpus
    for folder in sorted({p.parent for p in paths}):
        arrays = load(folder / "shape.npz")
        assert set(arrays) == {"betas", "gender"}
        assert arrays["betas"].dtype == np.float64 and arrays["betas"].shape == (16,)
        assert arrays["gender"].shape == () and arrays["gender"].item() in ("male", "female")
        motion = load(next(p for p in paths if p.parent == folder))
        np.testing.assert_array_equal(arrays["betas"], motion["betas"])  # one body per subject


def test_adapter_reads_motions_and_skips_shape_files(corpus):
    from mob_builder.corpora.amass import AmassAdapter
    from mob_builder.errors import SkippedSource

    root, paths = corpus
    adapter = AmassAdapter()
    for path in paths[:7]:
        arrays = load(path)
        (seq,) = adapter.read(path, root)
        assert seq.num_frames == arrays["poses"].shape[0]
        assert seq.fps == pytest.approx(frame_rate(arrays))
        assert seq.gender in ("male", "female")
    with pytest.raises(SkippedSource):
        adapter.read(root / "DemoSubject01" / "shape.npz", root)


def test_deterministic_and_seeded(corpus, tmp_path):
    root, _ = corpus
    again = demo.write_demo_corpus(tmp_path / "again", n=4, seed=0, body=demo.DemoBody())
    assert len(again) == 4
    for b in again:  # file i does not depend on n: the first 4 files of n=24 again
        a = root / b.relative_to(tmp_path / "again")
        first, second = load(a), load(b)
        assert list(first) == list(second)
        for key in first:
            np.testing.assert_array_equal(first[key], second[key], err_msg=f"{a.name}:{key}")
            assert first[key].dtype == second[key].dtype
    np.testing.assert_array_equal(load(root / "DemoSubject01" / "shape.npz")["betas"],
                                  load(tmp_path / "again" / "DemoSubject01" / "shape.npz")["betas"])
    other = demo.write_demo_corpus(tmp_path / "other", n=2, seed=1)
    for b in other:
        first, second = load(root / b.relative_to(tmp_path / "other")), load(b)
        assert not np.array_equal(first["poses"], second["poses"])
        assert not np.array_equal(first["trans"], second["trans"])


def array_digest(path: Path) -> str:
    """sha256 (first 16 hex digits) over every array of an npz file, in stored order: key,
    dtype, shape and values. Independent of the zip container, so only data changes count.

    Floating-point values are hashed rounded to 1e-6 (m, rad): numpy's vectorised sin/cos
    differ in the last bit between CPUs (AVX-512 Xeon vs AVX2 EPYC), and a data change
    worth pinning is far larger than that.
    """
    digest = hashlib.sha256()
    with np.load(path, allow_pickle=False) as data:
        for key in data.files:
            array = np.ascontiguousarray(data[key])
            digest.update(f"{key}|{array.dtype.str}|{array.shape}\0".encode())
            if array.dtype.kind == "f":
                array = np.round(array.astype(np.float64), 6) + 0.0  # + 0.0: -0.0 and 0.0 hash alike
            digest.update(array.tobytes())
    return digest.hexdigest()[:16]


#: The v1 demo corpus: ``mob-builder demo-corpus DIR --n 24 --seed 0`` as written by the
#: single-module ``mob_builder/demo.py`` (commit 4a93978), hashed by :func:`array_digest`
#: (regenerated from 4a93978's own code when the digest began rounding floats).
#: Any change to the generated data must change this table deliberately (a new corpus version).
V1_DEMO_CORPUS = {
    "DemoSubject01/crouch_02_poses.npz": "d9d2f81fa227580a",
    "DemoSubject01/reach_03_poses.npz": "e8b4c89cff171d87",
    "DemoSubject01/shape.npz": "2cc2273430cc3a44",
    "DemoSubject01/sit_stand_01_poses.npz": "e4f72838071b4ab7",
    "DemoSubject01/walk_arc_02_poses.npz": "2d7ad2ede627fec9",
    "DemoSubject01/walk_scurve_03_poses.npz": "1c2992971ba8cd89",
    "DemoSubject01/walk_straight_01_poses.npz": "9a941f935977b67a",
    "DemoSubject02/crouch_01_poses.npz": "5127f9090e064525",
    "DemoSubject02/reach_02_poses.npz": "1686417a131f07bc",
    "DemoSubject02/shape.npz": "21d1513bbd2ffff6",
    "DemoSubject02/turn_in_place_03_poses.npz": "d28b46e1e4f232ca",
    "DemoSubject02/walk_arc_01_poses.npz": "260e607fa2b42eb3",
    "DemoSubject02/walk_scurve_02_poses.npz": "6caaedcc2e98c2e5",
    "DemoSubject02/walk_straight_04_poses.npz": "c44bd16280b35d18",
    "DemoSubject03/reach_01_poses.npz": "de713eb2525fbb29",
    "DemoSubject03/shape.npz": "6a5091774628f0db",
    "DemoSubject03/sit_stand_03_poses.npz": "f82adbc0a8340cb4",
    "DemoSubject03/turn_in_place_02_poses.npz": "33f9c23284adcb8b",
    "DemoSubject03/walk_arc_04_poses.npz": "66bde60a2873bc27",
    "DemoSubject03/walk_scurve_01_poses.npz": "216ddcfb63a3a91d",
    "DemoSubject03/walk_straight_03_poses.npz": "4d6d3b185956497c",
    "DemoSubject04/crouch_03_poses.npz": "9ff0a156c7543de4",
    "DemoSubject04/shape.npz": "55d8302bb995af53",
    "DemoSubject04/sit_stand_02_poses.npz": "85d8c2579982f757",
    "DemoSubject04/turn_in_place_01_poses.npz": "f05920cc2ffa65f9",
    "DemoSubject04/walk_arc_03_poses.npz": "0f934226881b897d",
    "DemoSubject04/walk_scurve_04_poses.npz": "48bace5dd09fea83",
    "DemoSubject04/walk_straight_02_poses.npz": "d81acbdc7f99fd7a",
}


def test_demo_corpus_is_the_v1_corpus(corpus):
    root, _ = corpus
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != "demo_corpus.json")
    assert {p.relative_to(root).as_posix(): array_digest(p) for p in files} == V1_DEMO_CORPUS


def test_motions_use_the_body_they_are_given(mannequin):
    """No hidden body: the given one poses every motion, its legs are measured once per DemoBody."""
    calls = []

    class Counting:
        name = "counting"

        def pose(self, seq, start, stop):
            calls.append(seq.source)
            return mannequin.pose(seq, start, stop)

    body = demo.DemoBody(Counting())
    first = demo.demo_motion("walk_straight", np.random.default_rng(2), 30.0, 2.5, body=body)
    demo.demo_motion("walk_arc", np.random.default_rng(3), 30.0, 2.5, body=body)
    assert calls == ["demo:rest", "demo:walk_straight", "demo:walk_arc"]
    again = demo.demo_motion("walk_straight", np.random.default_rng(2), 30.0, 2.5, body=demo.DemoBody(mannequin))
    np.testing.assert_array_equal(first["trans"], again["trans"])


def test_demo_motion_api():
    out = demo.demo_motion("walk_straight", np.random.default_rng(5), 30.0, 3.0)
    assert set(out) == MOTION_KEYS | {"mocap_framerate"}
    assert out["poses"].shape == (91, 156) and out["trans"].shape == (91, 3)
    assert float(out["mocap_framerate"]) == 30.0
    same = demo.demo_motion("walk_straight", np.random.default_rng(5), 30.0, 3.0, body=demo.DemoBody())
    np.testing.assert_array_equal(out["poses"], same["poses"])
    np.testing.assert_array_equal(out["trans"], same["trans"])
    with pytest.raises(ValueError):
        demo.demo_motion("moonwalk", np.random.default_rng(0), 30.0, 3.0)


# --------------------------------------------------------------------------- plausible motion


def test_every_motion_is_finite_and_stands_on_the_floor(posed):
    for path, p in posed.items():
        assert p["vertices_finite"], path
        height = p["high"] - p["low"]
        assert 1.5 <= height[0] <= 1.9, (path.name, height[0])  # every motion starts standing
        # some part of the body always rests on the floor: no floating, no sinking
        floor = p["low"].min()
        assert (p["low"] - floor).max() < 0.05, (path.name, (p["low"] - floor).max())
        joints = p["joints"]
        # arms hang at the start (a sign error on the shoulders would raise them)
        for side in ("left", "right"):
            drop = joints[0, J[f"{side}_shoulder"], 2] - joints[0, J[f"{side}_wrist"], 2]
            assert drop > 0.3, (path.name, side, drop)
        # the toes point the way the body faces (summed: one foot may be rolling onto its toes)
        forward = forward_vectors(joints[:1])[0]
        toes = sum(joints[0, J[f"{side}_foot"]] - joints[0, J[f"{side}_ankle"]] for side in ("left", "right"))
        assert toes @ forward > 0.1, (path.name, toes @ forward)


def test_walks_travel_facing_forward_without_skating(posed):
    walks = {path: p for path, p in posed.items() if p["kind"] in demo.WALK_KINDS}
    assert len(walks) >= 9
    for path, p in walks.items():
        joints, dt = p["joints"], p["dt"]
        height = p["high"] - p["low"]
        assert height.min() >= 1.5 and height.max() <= 1.9, path.name
        pelvis = joints[:, 0]
        assert np.linalg.norm(pelvis[-1, :2] - pelvis[0, :2]) > 1.0, path.name
        w = max(1, int(round(0.5 / dt)))
        velocity = (pelvis[2 * w:, :2] - pelvis[:-2 * w, :2]) / (2 * w * dt)
        speed = np.linalg.norm(velocity, axis=1)
        moving = speed > 0.3
        assert moving.mean() > 0.8, path.name
        forward = forward_vectors(joints)[w:-w, :2]
        cos = np.sum(forward * velocity, axis=1)[moving] / speed[moving]
        assert cos.min() > 0.7, (path.name, cos.min())
        assert 0.6 < np.median(speed) < 1.8, (path.name, np.median(speed))
        # vertices in floor contact stay put (stance feet do not slide)
        assert np.median(p["contact_speed"]) < 0.1, (path.name, np.median(p["contact_speed"]))


def test_arcs_and_curves_turn(posed):
    for path, p in posed.items():
        if p["kind"] not in ("walk_arc", "walk_scurve", "turn_in_place"):
            continue
        heading = np.unwrap(np.arctan2(*forward_vectors(p["joints"])[:, 1::-1].T))
        swing = heading.max() - heading.min()
        assert swing > np.radians(40), (path.name, np.degrees(swing))
        if p["kind"] == "turn_in_place":
            assert swing > np.radians(80), (path.name, np.degrees(swing))
            pelvis = p["joints"][:, 0, :2]
            assert np.linalg.norm(pelvis - pelvis[0], axis=1).max() < 0.5, path.name


def test_sit_and_crouch_lower_the_pelvis(posed):
    found = set()
    for path, p in posed.items():
        if p["kind"] not in ("sit_stand", "crouch"):
            continue
        found.add(p["kind"])
        joints = p["joints"]
        pelvis_z = joints[:, 0, 2]
        low = int(np.argmin(pelvis_z))
        assert pelvis_z[0] - pelvis_z[low] > 0.3, (path.name, pelvis_z[0] - pelvis_z[low])
        assert pelvis_z[-1] - pelvis_z[low] > 0.3, path.name  # and stands up again
        # hips flex: the knees come forward of the pelvis (a sign error sends them back)
        forward = forward_vectors(joints[low:low + 1])[0]
        for side in ("left", "right"):
            knee = joints[low, J[f"{side}_knee"]] - joints[low, 0]
            assert knee @ forward > 0.2, (path.name, side, knee @ forward)
        # the feet stay where they were
        ankles = joints[:, [J["left_ankle"], J["right_ankle"]], :2]
        assert np.linalg.norm(ankles - ankles[0], axis=-1).max() < 0.05, path.name
    assert found == {"sit_stand", "crouch"}


def test_reach_raises_an_arm_in_front(posed):
    reaches = [(path, p) for path, p in posed.items() if p["kind"] == "reach"]
    assert reaches
    for path, p in reaches:
        joints = p["joints"]
        wrists = joints[:, [J["left_wrist"], J["right_wrist"]]]
        rise = wrists[:, :, 2] - wrists[0, :, 2]
        frame, side = np.unravel_index(np.argmax(rise), rise.shape)
        assert rise[frame, side] > 0.3, path.name
        forward = forward_vectors(joints[frame:frame + 1])[0]
        assert (wrists[frame, side] - joints[frame, 0]) @ forward > 0.05, path.name
        assert rise[-1].max() < 0.1, path.name  # and lowers it again


def test_demo_corpus_keeps_test_captures(corpus):
    """The 24-file demo store has a test split: the ingest's held-out fraction (over the
    discovered source ids, as ``pipeline.ingest`` computes it) puts 3 of its captures in test."""
    from mob_builder.splits import DEFAULT_TEST_FRACTION, held_out_fraction, split_of

    root, files = corpus
    sources = [p.relative_to(root).as_posix() for p in files]
    fraction = held_out_fraction("amass", sources, DEFAULT_TEST_FRACTION)
    test = [s for s in sources if split_of("amass", s, fraction) == "test"]
    assert len(test) == 3 and fraction > DEFAULT_TEST_FRACTION
