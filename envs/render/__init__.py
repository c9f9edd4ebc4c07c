"""Drawing the world: B-mode overlays of shapes (:mod:`~envs.render.overlay`), closed
display meshes of completed clouds (:mod:`~envs.render.cloud_mesh`), the one MuJoCo
scene renderer (:mod:`~envs.render.scene`) and the spine view built on it
(:mod:`~envs.render.spine_view`), rerun recordings (:mod:`~envs.render.rerun_log`) and
robot videos (:mod:`~envs.render.robot_video`, a CLI)."""
