name: gta_human
title: "GTA-Human / GTA-Human II: Playing for 3D Human Recovery (Cai et al., TPAMI 2024)"
homepage: https://github.com/caizhongang/gta-human_toolbox
licence: the terms of the toolbox README and download pages (research use; not re-checked here)
obtain: >-
  Download gta-human_release (v1, SMPL) and/or gta-human_v2_release (v2, SMPL-X) from the
  OpenXLab dataset OpenXDLab/GTA-Human or the Hugging Face dataset caizhongang/GTA-Human linked
  in the toolbox README; unzip "*.zip" (v1) / 7z x "*.7z" (v2). Only annotations/ is needed
  (images/ and point_clouds/ are not read). MOB never redistributes GTA-Human.
adapter: gta_human
family: smpl
native_fps: 15
up_axis: camera
units: m
mirror: true
expected_sequences: 40000
exclusions:
  - "v2 annotations/seq_*/<pid>.npz with is_valid_smplx false (13,168 persons per the README): no SMPL-X parameters; reported as skipped"
  - "v2 files whose body_pose has 69 values per frame (the README's shape, contradicted by both official loaders): reported as failed"
format_source:
  - repository: caizhongang/gta-human_toolbox
    file: gta-human/README.md
  - repository: caizhongang/gta-human_toolbox
    file: gta-human/visualizer.py
  - repository: caizhongang/gta-human_toolbox
    file: gta-human_v2/README.md
  - repository: caizhongang/gta-human_toolbox
    file: gta-human_v2/visualizer_3d.py
  - repository: open-mmlab/mmhuman3d
    file: mmhuman3d/data/data_converters/gta_human.py
  - repository: open-mmlab/mmhuman3d
    file: mmhuman3d/data/data_converters/gta_human2.py
layout: |
  <MOB_DATA_ROOT>/GTA-Human/                       (the release folder: gta-human_release/ or gta-human_v2_release/)
    annotations/seq_XXXXXXXX.pkl                   v1: pickled dict, one person per sequence
      global_orient [n,3], body_pose [n,69] (SMPL axis-angle), betas [n,10] (per frame), transl [n,3],
      is_male, fov (50), num_frames, keypoints_2d [n,100,3], keypoints_3d [n,100,4], occ, self_occ,
      bbox_xywh, weather, daytime, location_tag
    annotations/seq_XXXXXXXX/<pid>.npz             v2: one npz per person (scalars as 0-d arrays)
      v1 keys with body_pose [n,63] (SMPL-X), left/right_hand_pose [n,24] (PCA), is_valid_smplx, ped_action
    annotations_single_person/seq_XXXXXXXX_PPPPPP.npz, annotations_multiple_person/...   (mmhuman3d's v2 layout, also read)
    images/seq_XXXXXXXX/%08d.jpeg, point_clouds/...  (not read)
notes: >-
  Parameters are in the OpenCV camera frame (x right, y down, z forward), metres (implied by the
  official projection, not stated); no camera extrinsics are released. The adapter flips the
  camera frame to y-up (180 degrees about x) and turns it z-up with the camera at the origin:
  gravity is only approximately -z because the GTA camera may be tilted, and the floor is re-set
  per sequence downstream anyway. The frame rate is not stored or stated: 15 fps is the rate of
  the official visualizers' videos (unconfirmed). Fits are posed with the neutral model as the
  official visualizers do (is_male is kept in meta); per-frame betas are averaged. v2 hands are
  24 PCA coefficients (flat_hand_mean=True in the official loader) that need the licensed SMPL-X
  basis: they are not decoded, and are posed as the zero coefficients' hand of that loader, a flat
  hand (not SMPL-X's relaxed mean). The OpenCV -> y-up -> z-up turn is exact about the posing
  body's pelvis (transl -> R (transl + J0) - J0). The v2 persons of one sequence
  share meta.capture (the sequence name). The paper's 40k sequences presumably combine v1
  (20,005) and v2 (~35k valid persons); which subset it used is not stated.
