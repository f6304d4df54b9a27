"""``usvs bench track --seed N``: every condition on another speckle realisation."""
import dataclasses
import json

import pytest

from usvs.pipeline.bench.track import CONDITIONS, SPECKLE_SEED, _renderer_key, _scene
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
