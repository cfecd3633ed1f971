"""The dataset splits `coperc dataset` writes, and the traffic seed of each.

Splits never share traffic with each other nor with `coperc run`, which simulates the
scenario's own seed: each split offsets that seed by its own amount.
"""

from __future__ import annotations

SPLIT_SEED_OFFSET = {"train": 10000, "validate": 11000, "test": 12000}


def split_seed(scenario_seed: int, split: str) -> int:
    """The traffic and appearance seed of `split` for a scenario whose own seed is `scenario_seed`."""
    return scenario_seed + SPLIT_SEED_OFFSET[split]
