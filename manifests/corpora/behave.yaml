name: behave
title: "BEHAVE: Dataset and Method for Tracking Human Object Interactions (Bhatnagar et al., CVPR 2022)"
homepage: https://virtualhumans.mpi-inf.mpg.de/behave/
licence: BEHAVE licence (non-commercial scientific research only)
obtain: >-
  Register on the homepage, accept the licence and download behave-30fps-params-v1.tar (the 30 fps
  SMPL-H parameters, one folder per sequence) and, if wanted, the per-frame release (sequences/ with
  person/fit02 fits). MOB never redistributes BEHAVE.
adapter: behave
family: smplh
native_fps: 30
up_axis: camera
units: m
mirror: true
expected_sequences: 600
exclusions:
  - "*/object_fit_all.npz and <obj>/fit01/*: object poses, not a body; not read"
  - "sequences/<seq>/t*/k*.mocap.json: FrankMocap estimates, not ground truth; not read"
  - "sequences/<seq>/ (per-frame keyframes) of any sequence that behave-30fps-params-v1 also holds: the two releases' poses differ (issues #31, #38), only the 30 fps one is read"
format_source:
  - repository: xiexh20/behave-dataset
    file: README.md
  - repository: xiexh20/behave-dataset
    file: tools/smpl_params2mesh.py
  - repository: xiexh20/behave-dataset
    file: data/frame_data.py
  - repository: xiexh20/behave-dataset
    file: data/seq_utils.py
  - repository: xiexh20/behave-dataset
    file: data/kinect_transform.py
layout: |
  <MOB_DATA_ROOT>/BEHAVE/behave-30fps-params-v1/<seq>/smpl_fit_all.npz   (or .../sequences/<seq>/)
      poses [T,156] SMPL-H axis-angle (root, body, 2x15 fingers), betas [T,10], trans [T,3] m,
      frame_times [T] ('t0003.033', seconds)
  <MOB_DATA_ROOT>/BEHAVE/behave-30fps-params-v1/<seq>/info.json   (gender; else sequences/<seq>/info.json)
  <MOB_DATA_ROOT>/BEHAVE/sequences/<seq>/info.json                (config, intrinsic, cat, gender, empty, kinects, beta)
  <MOB_DATA_ROOT>/BEHAVE/sequences/<seq>/t<SSSS.mmm>/person/fit02/person_fit.pkl
      pose (156,), betas (10,), trans (3,)   (keyframes at about 1 fps)
  <seq> = Date0D_Sub0S_<object>[_<action>][_part2]; frame of all parameters: Kinect k1 colour camera
  (OpenCV, y down), converted by a 180 degree turn about x (y-up) and then y-up -> z-up.
notes: >-
  The npz keys (poses, betas, trans, frame_times) come from third-party loaders of
  behave-30fps-params-v1 (several agree), not from official code; the 30 fps rate is not stored
  (release name and README). Unconfirmed: that the npz shares the pickles' y-down camera frame (the
  maintainer says it comes from "additional data processing"); the adapter flips it like the
  pickles and fails a sequence whose body leans more than 30 degrees from +z on the median (the
  upright check every adapter shares), naming this convention. Gaps in frame_times / keyframe
  times: gaps up to 0.2 s are interpolated, a longer gap splits the sequence into runs (every run of
  at least 0.3 s is a sequence of its own, id ...#0@<first slot>, same split), under half the
  frames usable fails the sequence. Per-frame sequences keep the keyframe
  rate (median step of the t<seconds> folders, about 1 fps). The floor is slightly tilted in the
  camera frame (issue #37); not corrected. Hands are stored but near the mean hand (broken glove,
  issues #33/#35). The flip is exact about the posing body's pelvis (transl -> R (transl + J0) - J0): a stored
  motion lies in the k1 camera's frame turned z-up.
