"""Real SMPL / SMPL-H / SMPL-X bodies through the ``smplx`` package, from a user's model folder.

The licensed model files are never bundled; pass the folder that holds them. Each sequence is
posed with the model of its own family and gender. Accepted layouts under ``model_dir``:

* ``smplx.create``'s: ``smplh/SMPLH_FEMALE.pkl``, ``smplx/SMPLX_NEUTRAL.npz``, ``smpl/SMPL_MALE.pkl``
* flat: ``SMPLH_FEMALE.npz`` ... directly in ``model_dir``
* AMASS / human_body_prior's: ``smplh/female/model.npz``

A missing gender falls back to the neutral model of the family (recorded in the report).

**Pickles.** ``smplx`` unpickles ``.pkl`` model files, which can run code: they must come from
the official downloads. Where a folder holds both an ``.npz`` and a ``.pkl`` of a model, the
``.npz`` is used (in every layout), and the file used is logged and recorded (``model_file``).

**Betas.** ``smplx`` keeps only 10 shape coefficients of any model file with fewer than 300
(SMPL, SMPL-H), so AMASS's 16 SMPL-H betas would silently lose 6. We restore every coefficient
the file has, up to the number the sequence carries, and record ``betas_used``; a sequence
with more betas than its model file has is posed with the file's count and reported.
"""

from __future__ import annotations

import contextlib
import io
import logging
import pickle
from pathlib import Path

import numpy as np
import torch

from mob_builder.body.base import PosedFrames
from mob_builder.conventions import NUM_BODY_JOINTS
from mob_builder.errors import BodyModelError
from mob_builder.motion import MotionSequence

log = logging.getLogger(__name__)

_TYPES = {"smpl": "smpl", "smplh": "smplh", "smplx": "smplx"}


def find_model_file(model_dir: Path, model_type: str, gender: str) -> Path | None:
    """First existing model file for (type, gender) under ``model_dir`` (see module docs): any
    ``.npz`` layout before any ``.pkl``, since smplx unpickles ``.pkl`` files."""
    upper = f"{model_type.upper()}_{gender.upper()}"
    candidates = [model_dir / model_type / f"{upper}.npz", model_dir / f"{upper}.npz",
                  model_dir / model_type / gender / "model.npz",
                  model_dir / model_type / f"{upper}.pkl", model_dir / f"{upper}.pkl"]
    return next((path for path in candidates if path.is_file()), None)


def _shape_components(path: Path) -> np.ndarray:
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:  # shapedirs is numeric: no unpickling needed
            return np.asarray(data["shapedirs"])
    with open(path, "rb") as handle:
        data = pickle.load(handle, encoding="latin1")
    return np.asarray(data["shapedirs"])


class SmplxBody:
    """:class:`~mob_builder.body.base.BodyModel` over ``smplx`` models in ``model_dir``."""

    def __init__(self, model_dir: str | Path) -> None:
        self.model_dir = Path(model_dir).expanduser().resolve()
        if not self.model_dir.is_dir():
            raise BodyModelError(f"--model-dir {self.model_dir} is not a folder")
        self.name = "smplx"
        self._models: dict[tuple[str, str, int], tuple[torch.nn.Module, dict]] = {}

    def _model(self, seq: MotionSequence) -> tuple[torch.nn.Module, dict]:
        import smplx

        model_type = _TYPES[seq.family]
        wanted = int(seq.betas.shape[0])
        key = (model_type, seq.gender, wanted)
        if key in self._models:
            return self._models[key]
        gender = seq.gender
        path = find_model_file(self.model_dir, model_type, gender)
        if path is None and gender != "neutral":
            gender = "neutral"
            path = find_model_file(self.model_dir, model_type, gender)
        if path is None:
            raise BodyModelError(
                f"no {model_type.upper()} model for gender {seq.gender!r} in {self.model_dir} "
                f"(looked for {model_type}/{model_type.upper()}_{seq.gender.upper()}.npz|pkl, "
                f"{model_type.upper()}_{seq.gender.upper()}.npz|pkl and {model_type}/{seq.gender}/model.npz)"
            )
        if path.suffix == ".pkl":
            log.warning("%s model (%s): using %s, which smplx unpickles (use the official download; an .npz "
                        "beside it would be preferred)", model_type, gender, path)
        else:
            log.info("%s model (%s): using %s", model_type, gender, path)
        kwargs = dict(gender=gender, ext=path.suffix[1:], num_betas=max(wanted, 1), batch_size=1)
        if model_type in ("smplh", "smplx"):
            kwargs.update(use_pca=False, flat_hand_mean=True)
        if model_type == "smplx":
            kwargs.update(num_expression_coeffs=10, use_face_contour=False)
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # its "only 10 shape coefficients" note; handled below
                # the class itself: smplx.create takes the type from the file name, which AMASS's model.npz lacks
                model = getattr(smplx, model_type.upper())(str(path), **kwargs)
            available = _shape_components(path)
        except Exception as exc:
            raise BodyModelError(f"{path}: smplx could not load this {model_type} model: {exc}") from exc
        limit = available.shape[-1] if model_type != "smplx" else min(available.shape[-1], 300)
        used = min(wanted, limit)
        if used > model.num_betas:  # undo smplx's silent cut to 10
            full = torch.as_tensor(available[:, :, :used], dtype=torch.float32)
            model.shapedirs = full
            model._num_betas = used
        used = min(used, model.num_betas)
        info = {"model_file": str(path), "gender_used": gender, "betas_used": used, "betas_given": wanted}
        model.eval()
        self._models[key] = (model, info)
        return model, info

    def describe(self, seq: MotionSequence) -> dict:
        """What posing ``seq`` used: model file, gender, betas kept (for the build report)."""
        return dict(self._model(seq)[1])

    def faces(self, seq: MotionSequence) -> np.ndarray:
        model, _ = self._model(seq)
        return np.asarray(model.faces, dtype=np.int64)

    def rest_pelvis(self, seq: MotionSequence) -> np.ndarray:
        zero = seq.replace(poses=np.zeros_like(seq.poses[:2]), trans=np.zeros_like(seq.trans[:2]))
        return self.pose(zero, 0, 1).joints[0, 0].astype(np.float64)

    @torch.no_grad()
    def pose(self, seq: MotionSequence, start: int, stop: int) -> PosedFrames:
        model, info = self._model(seq)
        poses = torch.as_tensor(seq.poses[start:stop], dtype=torch.float32)
        count = poses.shape[0]
        betas = torch.zeros((count, model.num_betas))
        used = info["betas_used"]
        betas[:, :used] = torch.as_tensor(seq.betas[:used])
        args = dict(
            betas=betas,
            global_orient=poses[:, 0],
            transl=torch.as_tensor(seq.trans[start:stop], dtype=torch.float32),
            return_verts=True,
        )
        body = poses[:, 1:NUM_BODY_JOINTS].reshape(count, -1)
        if seq.family == "smpl":
            args["body_pose"] = torch.cat([body, torch.zeros(count, 6)], dim=1)  # + 2 SMPL hand joints
        else:
            args.update(body_pose=body, left_hand_pose=poses[:, 22:37].reshape(count, -1),
                        right_hand_pose=poses[:, 37:52].reshape(count, -1))
        if seq.family == "smplx":
            zeros3 = torch.zeros(count, 3)
            args.update(jaw_pose=zeros3, leye_pose=zeros3, reye_pose=zeros3,
                        expression=torch.zeros(count, model.num_expression_coeffs))
        out = model(**args)
        return PosedFrames(vertices=out.vertices.numpy(), joints=out.joints[:, :NUM_BODY_JOINTS].numpy())
