"""matplotlib for the figure commands, on the Agg backend (no display), imported on first use.

Importing pyplot takes ~0.5 s and only the commands that draw need it, so every figure function
calls :func:`pyplot` instead of importing matplotlib at module top.
"""

from __future__ import annotations


def pyplot():
    import matplotlib  # lazy: heavy, and only figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
