"""Drawing the world: B-mode overlays of shapes (:mod:`~envs.render.overlay`), the one
MuJoCo scene renderer (:mod:`~envs.render.scene`) and robot videos
(:mod:`~envs.render.robot_video`, a CLI)."""
