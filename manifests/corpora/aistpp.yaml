name: aistpp
title: "AIST++: AI Choreographer dance motion (Li et al., ICCV 2021)"
homepage: https://google.github.io/aistplusplus_dataset
licence: AIST++ annotations CC BY 4.0 (the AIST Dance Video DB videos have their own terms)
obtain: >-
  Download the annotations (fullset.zip, 20210308 release) from the download page and unzip it.
  Point MOB at the annotation folder (the one holding motions/ and ignore_list.txt).
adapter: aistpp
family: smpl
native_fps: 60
up_axis: y
units: m
mirror: true
expected_sequences: 1400
exclusions:
  - "sequences listed in ignore_list.txt (poor reconstructions, per the authors): reported as skipped"
format_source:
  - repository: google/aistplusplus_api
    file: README.md
  - repository: google/aistplusplus_api
    file: aist_plusplus/loader.py
  - repository: google/aistplusplus_api
    file: processing/run_estimate_smpl.py
  - repository: liruilong940607/smplx
    file: smplx/body_models.py
  - repository: google/aistplusplus_dataset
    file: download.html
layout: |
  <MOB_DATA_ROOT>/AIST++/motions/<seq_name>.pkl   one plain pickle per sequence (read), e.g.
                                                   gBR_sBM_cAll_d04_mBR0_ch01.pkl
  <MOB_DATA_ROOT>/AIST++/ignore_list.txt          sequences to exclude, one name per line (read)
  <MOB_DATA_ROOT>/AIST++/keypoints2d/, keypoints3d/, cameras/, splits/ (not read)
  pickle keys: smpl_poses [N,72] (or [N,24,3]), smpl_trans [N,3] (scaled world units),
  smpl_scaling (one number, (1,) or (1,1)), smpl_loss (float)
notes: >-
  Translation in metres = smpl_trans / smpl_scaling (the fork's SMPL.forward scales the zero-beta body
  and adds smpl_trans). World y-up (third-party: EDGE dataset/dance_dataset.py), turned to z-up exactly about the posing
  body's pelvis (transl -> R (transl + J0) - J0). 60 fps
  exactly (download page), not stored. SMPL without fingers. No betas or gender are stored: the official
  fits keep betas at zero with SMPL(gender='MALE'), so MOB uses zeros(10) and "male" (deliberately not
  "neutral"). Ignore-list names are compared with the camera field normalised to cAll. The dtype of the
  released arrays is unconfirmed (float32 per the writer).
