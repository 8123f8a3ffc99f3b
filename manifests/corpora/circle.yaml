name: circle
title: "CIRCLE: Capture In Rich Contextual Environments (Araujo et al., CVPR 2023)"
homepage: https://stanford-tml.github.io/circle_dataset/
licence: the terms stated in the Stanford-TML/circle_dataset repository and website (not re-checked here)
obtain: >-
  Download CIRCLE_movement.zip ("Motion (SMPL-X and BVH) and headset trajectories") from the link
  in the Stanford-TML/circle_dataset README and unzip it inside the corpus folder (or use the
  CIRCLE_movement folder itself as the corpus folder). CIRCLE_assets.zip (scenes) is not needed.
  MOB never redistributes CIRCLE.
adapter: circle
family: smplx
native_fps: stored per file (mocap_frame_rate)
up_axis: y
units: m
mirror: true
expected_sequences: 14000
exclusions: []
format_source:
  - repository: Stanford-TML/circle_dataset
    file: README.md
  - repository: Stanford-TML/circle_dataset
    file: src/render/blender_render.py
  - repository: Stanford-TML/circle_dataset
    file: src/viewer/circle_viewer.py
layout: |
  <MOB_DATA_ROOT>/CIRCLE/CIRCLE_movement/<subject>/<scene_task>/<n>/<seq>/
    <seq>.npz       poses [N,165] (root 3 | body 63 | jaw+eyes 9 | hands 90), trans [N,3], betas [B],
                    gender (str), mocap_frame_rate
    <name>.bvh, vr_data.json   (not read)
  e.g. CIRCLE_movement/s2/bathroom1_lights_1_bathroom1/0/000_transition/000_transition.npz
notes: >-
  The npz come from MoSh++'s writer (load_as_amass_npz): only poses, trans, betas, mocap_frame_rate
  and gender are read (markers_latent_vids, a pickled dict, and the rest are never decompressed);
  betas are absent (none stored) for a fit to a personal v_template; a <gender>_stagei.npz beside a
  take (no motion) is skipped, not failed. Turning y-up into z-up is exact about the posing body's
  pelvis (transl -> R (transl + J0) - J0).
  Per the README all sequences are stored "Y up, -Z forward" (metres, the VR scene frame); the
  adapter turns y-up into z-up. The pose width is unconfirmed: 165 (SMPL-X) is expected and 156 is
  accepted; like the official renderer the adapter takes [:, :66] as root and body and [:, -90:]
  as both hands (full, not PCA; relative to the flat hand, inferred from human_body_prior's
  BodyModel). The frame rate is read from mocap_frame_rate (likely 120). Gendered SMPL-X models
  (gender key). The subject ids and the meaning of the <n> level are unconfirmed; discovery takes
  every npz four folders below CIRCLE_movement. The npz frames do not match the VR samples of
  vr_data.json (issue #6); the VR data is not used. The paper's 14k presumably counts mirrored
  copies of the ~7k takes (not stated).
