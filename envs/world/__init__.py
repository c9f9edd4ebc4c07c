"""The simulated world: everything a scan happens in, no perception and no policy.

- anatomy: :mod:`~envs.world.anatomy` (procedural lumbar spines, landmarks),
  :mod:`~envs.world.vertebra_shape`, :mod:`~envs.world.sdf`, :mod:`~envs.world.voxelize`,
  :mod:`~envs.world.morphometry`, :mod:`~envs.world.spine_views`;
- the patient: :mod:`~envs.world.phantom` (label volume + skin; from a spine, NIfTI or
  meshes), :mod:`~envs.world.phantom_build`, :mod:`~envs.world.soft_tissue`,
  :mod:`~envs.world.nifti_io`, :mod:`~envs.world.heightmap`;
- ultrasound: :mod:`~envs.world.us_probe` (curvilinear probe geometry),
  :mod:`~envs.world.acoustics`, :mod:`~envs.world.speckle`,
  :mod:`~envs.world.ultrasound` (B-mode simulation), :mod:`~envs.world.us_gallery` (CLI);
- the robot: :mod:`~envs.world.iiwa` (MJCF), :mod:`~envs.world.opspace` (impedance
  control), :mod:`~envs.world.robot` (``RobotSim``: force-controlled sweeps and fans);
- the operator: :mod:`~envs.world.protocols` (Linear, U-shape, Zig-Zag, operator points);
- ground truth and patient sources: :mod:`~envs.world.level_truth` (the true level of a
  point), :mod:`~envs.world.patients` (synthetic seeds, gel phantom, NIfTI files).

World frame (DESIGN.md), metres: patient prone, x to the patient's right, y cranial,
z up (posterior); right-handed.
"""
