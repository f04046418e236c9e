"""Hardware-in-the-loop over Zenoh: the twin node, the car-side device adapters, sessions."""
