"""Controllers: the RL agents (DDPG family) and classical baselines."""
