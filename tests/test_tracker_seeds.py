"""The confirmed state's targets over speckle realisations, not on the bench's one seed (slow)."""
import dataclasses

import numpy as np
import pytest

from usvs.pipeline.bench.track import CONDITIONS, run_condition

SEEDS = (11, 1, 2, 3, 4)  # the bench's default seed and four others
MAX_CONFIRMED_WRONG = 0.01  # point-frames confirmed more than 3 px from their echo (issue 21's target)


def _runs(name):
    cond = next(c for c in CONDITIONS if c.name == name)
    return [run_condition(dataclasses.replace(cond, seed=s), 120)["usvs"] for s in SEEDS]


@pytest.mark.slow
def test_at_5_db_no_seed_confirms_speckle():
    """On main before this test, 3 of these 5 seeds confirmed 2.1-4.2 % of their point-frames more
    than 3 px off (tracks started late on stale clicks, or on a grain beside the echo)."""
    runs = _runs("contrast-5dB")
    assert [r["confirmed_wrong_rate"] <= MAX_CONFIRMED_WRONG for r in runs] == [True] * len(SEEDS), \
        [r["confirmed_wrong_rate"] for r in runs]
    assert sum(r["id_switches"] for r in runs) == 0


@pytest.mark.slow
def test_at_10_db_the_seeds_confirm_speckle_rarely():
    """Over the seeds on average (one, 3, has an echo the speckle pulls 2-3 px for the whole run:
    2.5 % of its point-frames are confirmed more than 3 px off), and no identity switch."""
    runs = _runs("contrast-10dB")
    assert np.mean([r["confirmed_wrong_rate"] for r in runs]) <= MAX_CONFIRMED_WRONG
    assert sum(r["id_switches"] for r in runs) == 0
