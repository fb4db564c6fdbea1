"""The D2E loop's settings: the seeds its trials start from never collide."""

import pytest

from dlgpd_bringup.d2e_loop import LoopConfig


def test_selection_starts_are_their_own():
    config = LoopConfig(iterations=10, select_trials=5, seed=0)
    collected = {config.collect_seed(it) for it in range(1, 11)}
    assert collected == set(range(1, 11))
    assert not collected & set(range(config.select_seed, config.select_seed + 5))
    with pytest.raises(ValueError, match="overlap the collected episodes' 5001..5010"):
        LoopConfig(iterations=10, select_trials=5, seed=5)
    LoopConfig(iterations=10, select_trials=5, seed=5, select_seed=7000)  # moved away: fine
    with pytest.raises(ValueError, match="select_trials must be >= 0"):
        LoopConfig(iterations=1, select_trials=-1)
