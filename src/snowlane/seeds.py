"""Disjoint seed ranges: training episodes never share a seed with validation or evaluation.

* training: ``run_seed * 1_000_000 + episode`` for run seeds 0-99 (< 1e8);
* validation during training: ``VALIDATION_SEED_BASE + k``;
* evaluation (the 50-route Table II protocol, sweeps): ``EVALUATION_SEED_BASE + k``;
* fine-tuning rollouts in a calibrated twin (``snowlane fine-tune``): ``FINETUNE_SEED_BASE`` + ...;
* HIL sessions: ``HIL_SEED_BASE`` + k by default (apart from all of the above);
* recordings for transfer (``snowlane record``): ``RECORD_SEED_BASE`` + k, apart from the HIL
  sessions and the evaluation seeds a transfer experiment scores on;
* the perception dataset draws each split from its own range (``DATASET_SEED_BASE``): the
  training split from training seeds, validation and test from the validation and evaluation
  ranges (in their own towns: cedar and alder), so no perception training frame comes from a
  validation or evaluation episode.
"""

VALIDATION_SEED_BASE = 500_000_000
FINETUNE_SEED_BASE = 600_000_000
"""Fine-tuning rollouts in the calibrated twin: ``FINETUNE_SEED_BASE + 1_000_000 * run_seed + episode``."""
HIL_SEED_BASE = 700_000_000
RECORD_SEED_BASE = 800_000_000
EVALUATION_SEED_BASE = 900_000_000
DATASET_SEED_BASE = {"train": 0, "val": VALIDATION_SEED_BASE, "test": EVALUATION_SEED_BASE}
MAX_RUN_SEED = 99


def train_seed(run_seed: int, episode: int) -> int:
    if not 0 <= run_seed <= MAX_RUN_SEED:
        raise ValueError(f"run seed must be in [0, {MAX_RUN_SEED}] to keep training seeds disjoint, got {run_seed}")
    if episode >= 1_000_000:
        raise ValueError("more than 1e6 training episodes in one run would overlap the next run's seeds")
    return run_seed * 1_000_000 + episode
