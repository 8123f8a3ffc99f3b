name: flag3d
title: "FLAG3D: A 3D Fitness Activity Dataset with Language Instruction (Tang et al., CVPR 2023)"
homepage: https://andytang15.github.io/FLAG3D
licence: the terms of the FLAG3D request form on the project page (research use; not re-checked here)
obtain: >-
  Request the dataset from the project page; MOB needs only subset_smpl_param/ (one joblib pickle
  per sequence). MOB never redistributes FLAG3D.
adapter: flag3d
family: smpl
native_fps: 30
up_axis: z
units: m
mirror: true
expected_sequences: 14400
exclusions: []
format_source:
  - repository: open-mmlab/mmhuman3d
    file: mmhuman3d/data/data_converters/flag3d.py
  - repository: zju3dv/EasyMocap
    file: easymocap/smplmodel/body_model.py
  - repository: AndyTang15/FLAG3D
    file: gcn-c3d-mindspore/dataset/flag3d_format.py
layout: |
  <MOB_DATA_ROOT>/FLAG3D/
    subset_smpl_param/M###P###A###R###.pkl   joblib.dump of {poses [T,72], shapes [1,10], Rh [T,3], Th [T,3]}
    subset_image/<SEQ>/*.png, subset_video/, camera/s<scene>camera/camera<c>.txt,
    flag3d_keypoint_reformat.pkl              (not read)
notes: >-
  Keys and shapes are from the issue AndyTang15/FLAG3D#1 and the mmhuman3d converter (the only
  public loader, unfinished); the official directory tree is not documented. The Rh/Th convention
  is inferred from the key names only: EasyMocap's body model (verts = R(Rh) lbs(poses) + Th, the
  root slot turning about the rest pelvis) is converted exactly to standard SMPL about the posing
  body's own pelvis at the file's betas, J0(betas) (global = R(Rh) R(poses[:3]); transl = Th +
  R(Rh) J0 - J0; exact when posed with SMPL from --model-dir); verify on
  real data (poses[:, :3] should be about zero; meta.root_slot_max_angle records it). The world
  frame is taken as z-up metres (mmhuman3d treats Rh/Th as the mocap world; FLAG3D's 3D keypoints
  are z-up): unconfirmed, so a sequence whose body leans more than 30 degrees from +z on the median
  (the upright check every adapter shares) fails, naming where its up axis points. The frame rate is not stored: 30 fps from mmhuman3d's converter
  (unconfirmed; issue #1 asks and is unanswered). No gender is stored: neutral SMPL, no hands.
  joblib is not a MOB dependency: the adapter reads joblib's format (plain, zlib, gzip, bz2, xz,
  lzma; not lz4 or the pre-0.10 formats) and plain pickles with the standard library, and
  unpickles only numpy arrays and builtins.
