"""Experiments that join the other packages: the twin, the car, fine-tuning and the evaluation protocol."""
