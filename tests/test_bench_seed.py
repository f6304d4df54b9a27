"""``usvs bench track --seed N``: every condition on another speckle realisation."""
import dataclasses
import json

import numpy as np
import pytest

from usvs.pipeline.bench.track import CONDITIONS, SPECKLE_SEED, _renderer_key, _scene, run_condition
from usvs.pipeline.cli import main


def test_bench_track_seed_renders_another_speckle_and_says_so(capsys):
    static = next(c for c in CONDITIONS if c.name == "static")
    other = dataclasses.replace(static, seed=5)
    assert static.seed == SPECKLE_SEED and _scene(static).medium.seed == SPECKLE_SEED
    assert _scene(other).medium.seed == 5 and repr(_scene(other).reflectors) == repr(_scene(static).reflectors)
    assert _renderer_key(other) != _renderer_key(static)  # a renderer calibrated per speckle realisation
    assert main(["bench", "track", "--frames", "2", "--conditions", "static", "--seed", "5", "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["seed"] == 5 and res["detection_rate"] == 1.0
    with pytest.raises(SystemExit) as stop:  # numpy seeds are >= 0: the usage error, not a traceback
        main(["bench", "track", "--seed", "-1"])
    assert stop.value.code == 2 and "--seed: must be >= 0" in capsys.readouterr().err


def test_bench_track_on_several_seeds_scores_all_their_frames(capsys):
    """``--seed 5 6``: each condition on both speckle realisations, its figures over all their
    frames (equal counts: the RMSE is the root mean square of the two seeds' own)."""
    static = next(c for c in CONDITIONS if c.name == "static")
    own = [run_condition(dataclasses.replace(static, seed=s), 2)["usvs"] for s in (5, 6)]
    assert main(["bench", "track", "--frames", "2", "--conditions", "static", "--seed", "5", "6", "--json",
                 "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["seeds"] == [5, 6] and res["seed"] == [5, 6]
    assert res["rmse_px"] == pytest.approx(np.sqrt(np.mean([r["rmse_px"] ** 2 for r in own])), rel=1e-9)
    assert res["rmse_px"] != pytest.approx(own[0]["rmse_px"], rel=1e-3)  # not one seed's
    assert res["detection_rate"] == 1.0 and res["id_switches"] == 0
