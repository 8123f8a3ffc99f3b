"""The controller's contract: the canonical frame of a pose, the feature layout, canonical
occupancy and the windows computed from stored motion.

Everything here is shared by the windows build (``mob-builder windows``), the training loop and
inference, so that all of them see the same numbers: metres, z up, 30 FPS stored motion, a
10 FPS controller, ``True`` = solid.

* :mod:`~mob_builder.canonical.geometry`: headings, canonical frames, 6D rotations;
* :mod:`~mob_builder.canonical.features`: the feature layout (state, history, target, goal),
  its version, and :func:`~mob_builder.canonical.features.advance`;
* :mod:`~mob_builder.canonical.occupancy`: the 25^3 canonical occupancy around the body;
* :mod:`~mob_builder.canonical.volumes`: the scene volumes (one type) and the voxel-index maths
  every lookup uses;
* :mod:`~mob_builder.canonical.windows`: training windows of a stored sequence (compute only; stored by
  :mod:`mob_builder.store.windows`).
"""
