"""The irregular-spiral regression of the DP-AG paper (Section 6.1): the paper's protocol and an earlier one."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class SpiralRun:
    """The schedule both protocols share (``paper.run`` and ``next_step.run`` take it, with their own options).

    seeds: training seeds 0 .. seeds - 1; epochs per seed; n_spirals: spirals generated (train and test split);
    data_seed: the data's seed; gamma: the VJP strength; lr, batch_size: Adam's; progress: a tqdm bar.
    """

    seeds: int = 3
    epochs: int = 100
    n_spirals: int = 1000
    data_seed: int = 0
    gamma: float = 1.0
    lr: float = 1e-3
    batch_size: int = 32
    progress: bool = True

    def __post_init__(self) -> None:
        if self.seeds < 1 or self.epochs < 1:
            raise ValueError(f"seeds and epochs must be >= 1, got seeds={self.seeds}, epochs={self.epochs}")


DEFAULT_SCHEDULE = SpiralRun()
