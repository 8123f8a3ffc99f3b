name: fit3d
title: "AIFit / Fit3D: Automatic 3D Human-Interpretable Feedback Models for Fitness Training (Fieraru et al., CVPR 2021)"
homepage: http://vision.imar.ro/fit3d
licence: the Fit3D licence of the IMAR download site (registration required; terms not re-checked here)
obtain: >-
  Register on the homepage and download the training set; unpack it so that the corpus folder is
  the fit3d/ folder of the IMAR layout (train/<subject>/smplx/<action>.json). The test set has no
  SMPL-X ground truth. MOB never redistributes Fit3D.
adapter: fit3d
family: smplx
native_fps: 50
up_axis: z
units: m
mirror: true
expected_sequences: 4200
exclusions:
  - "test/: no SMPL-X ground truth released (nothing to discover)"
format_source:
  - repository: sminchisescu-research/imar_vision_datasets_tools
    file: util/dataset_util.py
  - repository: sminchisescu-research/imar_vision_datasets_tools
    file: util/smplx_util.py
  - repository: open-mmlab/mmhuman3d
    file: mmhuman3d/data/data_converters/sminchisescu.py
layout: |
  <MOB_DATA_ROOT>/Fit3D/
    info.json, template.json
    train/<subject>/smplx/<action>.json        SMPL-X, world frame: global_orient [T,1,3,3], body_pose [T,21,3,3],
                                              left/right_hand_pose [T,15,3,3], jaw/leye/reye_pose [T,1,3,3]
                                              (rotation matrices), betas [T,10], expression [T,10], transl [T,3]
    train/<subject>/joints3d_25/<action>.json, camera_parameters/<cam>/<action>.json, videos/, gpp/,
    rep_ann.json                               (not read)
notes: >-
  Parameters are SMPL-X neutral rotation matrices in the mocap world frame, used as is (the
  toolbox's get_world_smplx_params); hands are full 15-joint rotations, flat hand mean. The world
  up axis is not stated anywhere read: taken as z-up like CHI3D (same lab, capture and format;
  BUDDI's CHI3D loader maps +z to the camera's -y), unconfirmed; meta.body_up records the mean
  pelvis up direction of each sequence, and a sequence whose body leans more than 30 degrees from
  +z on the median (the upright check every adapter shares) fails, naming where its up axis points. Metres are implied, not stated. The frame
  rate is not stored: 50 fps (a third-party loader's default), unconfirmed. Per-frame betas are
  averaged; jaw, eyes and expression are dropped.
