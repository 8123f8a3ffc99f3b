"""Corpora as actually released (issue 10): files written the way each official writer writes them.

Each case reproduces one official writer's exact layout, keys we never read included:

* MoSh++'s ``MoSh.load_as_amass_npz`` (``nghorbani/moshpp`` ``mosh_head.py``): ``np.savez`` of its
  result dict, with the pickled-dict ``markers_latent_vids`` and gender as ``str``, and the
  ``<gender>_stagei.npz`` it writes beside the take (AMASS SMPL-X N, CIRCLE);
* CHI3D's first release (no person axis), FLAG3D's EasyMocap ``Rh``/``Th`` about J0(betas), y-up
  worlds that must fail, leaning BEHAVE bodies, a PROX-D recording with a 1 s gap, a SAMP pickle
  with 400 shape coefficients, GTA-Human II's flat hands, a mirroring cam2world.

Forward transforms are written here (or in ``tests/corpus_fixtures``), never taken from the adapters.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from mob_builder.corpora import get_corpus
from mob_builder.errors import SkippedSource, SourceError
from mob_builder.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from mob_builder.store.reader import MobStore
from pipeline.ingest import ingest
from tests.corpus_fixtures import WORLD_TO_Y_UP, Reference, walking_reference, write_pickle
from tests.corpus_fixtures import behave as behave_fixture
from tests.corpus_fixtures import chi3d as chi3d_fixture
from tests.corpus_fixtures import fit3d as fit3d_fixture
from tests.corpus_fixtures import flag3d as flag3d_fixture
from tests.corpus_fixtures import gta_human as gta_fixture
from tests.corpus_fixtures import proxd as proxd_fixture
from tests.corpus_fixtures import samp as samp_fixture
from tests.corpus_fixtures.amass import mosh_amass_npz


def rot_close(got, want, atol=1e-4):
    np.testing.assert_allclose(axis_angle_to_matrix(np.asarray(got, np.float64)), axis_angle_to_matrix(want),
                               atol=atol)


def in_frame(ref: Reference, rotation: np.ndarray) -> Reference:
    """``ref`` re-expressed in another world frame (exact for the posed body)."""
    orient, transl = ref.transformed(rotation)
    return dataclasses.replace(ref, global_orient=orient, transl=transl)


# --- MoSh++'s AMASS npz (SMPL-X N, CIRCLE) ---------------------------------------------------------


@pytest.mark.parametrize("corpus", ["amass", "circle"])
@pytest.mark.parametrize("v_template", [False, True])
def test_moshpp_takes_read_and_stage_i_files_are_skipped(corpus, v_template, tmp_path):
    ref = walking_reference(np.random.default_rng(1), 120.0, 30, "female", 16)
    if corpus == "amass":
        folder, frame = tmp_path / "BMLrub" / "rub001", np.eye(3)
    else:
        folder, frame = tmp_path / "CIRCLE_movement" / "s1" / "kitchen2_task_3_kitchen2" / "1" / "004_reach", WORLD_TO_Y_UP
    take, stagei = mosh_amass_npz(folder, "walk_stageii" if corpus == "amass" else "004_reach", ref, frame,
                                  v_template=v_template)
    assert stagei.name == "female_stagei.npz"
    adapter = get_corpus(corpus)
    assert set(adapter.discover(tmp_path)) == {take, stagei}
    with pytest.raises(SkippedSource, match="stage-I"):
        adapter.read(stagei, tmp_path)
    (seq,) = adapter.read(take, tmp_path)
    assert seq.family == "smplx" and seq.gender == "female" and seq.fps == 120.0
    rot_close(seq.poses[:, 0], ref.global_orient)
    rot_close(seq.poses[:, 22:], ref.hand_pose)
    np.testing.assert_allclose(seq.trans, ref.transl, atol=1e-4)
    assert seq.betas.shape == ((0,) if v_template else (16,))


def test_an_object_array_in_a_key_that_is_read_is_still_refused(tmp_path):
    ref = walking_reference(np.random.default_rng(2), 120.0, 12)
    take, _ = mosh_amass_npz(tmp_path / "A" / "s", "t_stageii", ref)
    data = dict(np.load(take, allow_pickle=True))
    data["trans"] = np.array([list(row) for row in data["trans"]] + [None], dtype=object)
    np.savez(take, **data)
    with pytest.raises(SourceError, match="'trans' holds Python objects"):
        get_corpus("amass").read(take, tmp_path)


# --- CHI3D's first release ------------------------------------------------------------------------


def test_chi3d_first_release_without_a_person_axis_is_one_person(tmp_path):
    ref = walking_reference(np.random.default_rng(3), 50.0, 20, "neutral", 10)
    path = chi3d_fixture._write_action(tmp_path, "s02", "Hug 3", [ref])
    layered = json.loads(path.read_text())
    path.write_text(json.dumps({key: value[0] for key, value in layered.items()}))  # [T, ...]: no person axis
    (seq,) = get_corpus("chi3d").read(path, tmp_path)
    assert seq.person == 0 and seq.num_frames == 20 and "first release" in seq.meta["layout"]
    rot_close(seq.poses[:, 0], ref.global_orient)
    rot_close(seq.poses[:, 1:22], ref.body_pose)
    np.testing.assert_allclose(seq.trans, ref.transl, atol=1e-4)
    np.testing.assert_allclose(seq.betas, ref.betas, atol=1e-6)


# --- up-axis guards -----------------------------------------------------------------------------


def test_flag3d_and_fit3d_worlds_that_are_y_up_fail_naming_the_axis(tmp_path):
    ref = in_frame(walking_reference(np.random.default_rng(4), 30.0, 20, "neutral", 10), WORLD_TO_Y_UP)
    flag = flag3d_fixture.joblib_dump(flag3d_fixture.encode(ref), tmp_path / "f" / "subset_smpl_param" / "M1.pkl")
    with pytest.raises(SourceError, match=r"not upright.*closest to world \+y"):
        get_corpus("flag3d").read(flag, tmp_path / "f")
    fit = fit3d_fixture._write(tmp_path / "x", "s03", "squat", fit3d_fixture.encode(ref), ref.num_frames)
    with pytest.raises(SourceError, match=r"not upright.*closest to world \+y"):
        get_corpus("fit3d").read(fit, tmp_path / "x")


def leaning(ref: Reference, degrees: float) -> Reference:
    """The same walk with the whole body tilted ``degrees`` about world x (pelvis in place)."""
    tilt = axis_angle_to_matrix(np.array([np.radians(degrees), 0.0, 0.0]))
    return dataclasses.replace(ref, global_orient=matrix_to_axis_angle(tilt @ ref.orient_matrices()))


@pytest.mark.parametrize("degrees, upright", [(6.0, True), (45.0, False)])
def test_behave_rejects_a_body_leaning_more_than_the_shared_threshold(degrees, upright, tmp_path):
    ref = leaning(walking_reference(np.random.default_rng(5), 30.0, 20, "male", 10), degrees)
    path = behave_fixture.write_npz(tmp_path, "Date01_Sub01_boxsmall_hand", ref)
    adapter = get_corpus("behave")
    if upright:
        (seq,) = adapter.read(path, tmp_path)
        rot_close(seq.poses[:, 0], ref.global_orient)
        np.testing.assert_allclose(seq.trans, ref.transl, atol=1e-4)
    else:
        with pytest.raises(SourceError, match="not upright.*45 degrees"):
            adapter.read(path, tmp_path)


def test_a_take_mostly_on_the_floor_passes_when_it_stands_up_somewhere(tmp_path):
    """Push-ups: lying (80 degrees) for 80 % of the take, standing for the rest, in a z-up world."""
    ref = walking_reference(np.random.default_rng(7), 30.0, 20, "male", 10)
    degrees = np.where(np.arange(ref.num_frames) < 0.2 * ref.num_frames, 0.0, 80.0)
    tilt = axis_angle_to_matrix(np.stack([np.radians(degrees), 0 * degrees, 0 * degrees], axis=-1))
    ref = dataclasses.replace(ref, global_orient=matrix_to_axis_angle(tilt @ ref.orient_matrices()))
    path = fit3d_fixture._write(tmp_path / "x", "s03", "pushup", fit3d_fixture.encode(ref), ref.num_frames)
    (seq,) = get_corpus("fit3d").read(path, tmp_path / "x")
    rot_close(seq.poses[:, 0], ref.global_orient)


# --- frame changes exact about J0(betas) of the posing body ---------------------------------------


class ShapedPelvis:
    """A posing body whose rest pelvis depends on the betas, as SMPL's does (J0 = J0(0) + D betas)."""

    name = "shaped-pelvis"

    def __init__(self) -> None:
        self.base = np.array([0.003, -0.35, 0.02])
        self.d = np.random.default_rng(6).normal(scale=0.02, size=(3, 10))

    def rest_pelvis(self, seq) -> np.ndarray:
        return self.base + self.d @ np.asarray(seq.betas, np.float64)[:10]


def test_flag3d_rh_th_pivot_on_the_pelvis_of_the_files_betas(tmp_path):
    ref = walking_reference(np.random.default_rng(7), 30.0, 24, "neutral", 10)
    ref.betas *= 4  # a shape far from the mean: J0(betas) is centimetres from J0(0)
    body = ShapedPelvis()
    j0 = body.base + body.d @ ref.betas
    path = flag3d_fixture.joblib_dump(flag3d_fixture.encode(ref, np.array([0.1, -0.2, 0.05]), pelvis=j0),
                                      tmp_path / "subset_smpl_param" / "M001P001A001R001.pkl")
    (seq,) = get_corpus("flag3d").use_body(body).read(path, tmp_path)
    rot_close(seq.poses[:, 0], ref.global_orient)
    np.testing.assert_allclose(seq.trans, ref.transl, atol=1e-4)


def test_a_proxd_motion_lies_in_its_scan_and_a_mirroring_cam2world_is_refused(tmp_path):
    ref = walking_reference(np.random.default_rng(8), 30.0, 16, "male", 10)
    folder = proxd_fixture.write_recording(tmp_path, "N0Sofa_00145_01", ref)
    (seq,) = get_corpus("proxd").read(folder, tmp_path)
    # the posed body lies where the fit put it in the scan (no (R - I) J0 shift)
    np.testing.assert_allclose(seq.trans, ref.transl, atol=1e-4)
    mirrored = proxd_fixture.CAM2WORLD["N0Sofa"] @ np.diag([-1.0, 1.0, 1.0, 1.0])
    (tmp_path / "cam2world" / "N0Sofa.json").write_text(json.dumps(mirrored.tolist()))
    with pytest.raises(SourceError, match="determinant -1"):
        get_corpus("proxd").read(folder, tmp_path)


# --- per-frame captures keep every run -------------------------------------------------------------


def test_a_proxd_recording_with_a_one_second_gap_keeps_both_parts(tmp_path):
    ref = walking_reference(np.random.default_rng(9), 30.0, 60, "male", 10)
    gap = range(20, 50)  # 30 frames = 1 s without a fit
    root = tmp_path / "proxd"
    folder = proxd_fixture.write_recording(root, "N0Sofa_00145_01", ref, skip=tuple(gap))
    parts = get_corpus("proxd").read(folder, root)
    assert [(s.meta["run"], s.num_frames) for s in parts] == [(0, 20), (50, 10)]
    for seq, frames in zip(parts, (slice(0, 20), slice(50, 60))):
        rot_close(seq.poses[:, 1:22], ref.body_pose[frames])
        np.testing.assert_allclose(seq.trans, ref.transl[frames], atol=1e-4)
    # built: two sequences of one capture, unique ids, one split
    summary = ingest(root, tmp_path / "mob.zarr", corpus="proxd", workers=0, progress=False, mirror=False)
    assert (summary.ingested_files, summary.sequences, summary.failed) == (1, 2, [])
    table = MobStore(str(tmp_path / "mob.zarr")).table
    ids = sorted(table["sequence_id"])
    assert ids == ["proxd/PROXD/N0Sofa_00145_01#0@0", "proxd/PROXD/N0Sofa_00145_01#0@50"]
    assert len(set(table["split"])) == 1


# --- SAMP betas, GTA-Human II hands ---------------------------------------------------------------


def test_samp_betas_as_moshpp_legacy_reader_takes_them(tmp_path):
    ref = walking_reference(np.random.default_rng(10), 120.0, 24, "male", 16)
    data = samp_fixture._data(ref)
    data["shape_est_betas"] = np.concatenate([ref.betas, np.random.default_rng(11).normal(size=384)])  # 400
    data["ps"]["num_betas"] = 16
    path = write_pickle(tmp_path / "pkl" / "chair_mo001_stageII.pkl", data)
    (seq,) = get_corpus("samp").read(path, tmp_path)
    np.testing.assert_allclose(seq.betas, ref.betas, atol=1e-6)
    del data["ps"]["num_betas"]  # MoSh++'s default: 16
    write_pickle(path, data)
    np.testing.assert_allclose(get_corpus("samp").read(path, tmp_path)[0].betas, ref.betas, atol=1e-6)
    data["vtemplate_fname"] = "/is/ps2/subject_template.ply"  # a personal template: no betas
    write_pickle(path, data)
    assert get_corpus("samp").read(path, tmp_path)[0].betas.shape == (0,)


def test_gta_human_v2_hands_follow_the_loaders_flat_hand_mean(tmp_path):
    refs = gta_fixture.references(np.random.default_rng(12))
    sources = gta_fixture.write(tmp_path, refs)
    (seq,) = get_corpus("gta_human").read(sources[1], tmp_path)  # the v2 npz
    assert seq.family == "smplx"
    np.testing.assert_array_equal(seq.poses[:, 22:], 0.0)  # zero PCA coefficients' pose: a flat hand
