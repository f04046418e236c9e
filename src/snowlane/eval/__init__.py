"""Evaluation: metrics, rollouts, the 50-route protocol, tables and figures."""
