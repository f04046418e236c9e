"""Perception: the clothoid/cubic centreline labeller (desnowing and the centreline DCNN: not yet)."""
