"""Perception: the desnowing network, the centreline-coefficient DCNN, the clothoid/cubic labeller and the
pipeline that runs them on a camera frame (``PerceptionPipeline``: frame -> desnowed frame -> c0..c3, d, phi)."""
