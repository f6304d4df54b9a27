"""Long runs (``pytest -m slow``): not part of the default suite."""
import pytest

from usvs.pipeline.bench.machine import rss_mb as _rss_mb
from usvs.pipeline.io.sequence import SequenceWriter, iter_sequence_frames
from usvs.render import Renderer, load_scenario


@pytest.mark.slow
def test_ten_thousand_frames_to_disk_in_constant_memory(tmp_path):
    sc = load_scenario("strings")
    r = Renderer(sc.probe, sc.scene)
    n_path = sc.motion.n_frames_hint()
    rss = {}
    with SequenceWriter(tmp_path, r.parameters()) as w:
        for i in range(10_000):
            w.add(r.render(sc.motion.pose(i % n_path), i))
            if i in (500, 9_999):
                rss[i] = _rss_mb()
            if i % 500 == 0:  # keep the disk small: only the stream's memory matters here
                for f in tmp_path.glob("frame_*.png"):
                    f.unlink()
    assert rss[9_999] - rss[500] < 20.0, rss
    assert sum(1 for _ in iter_sequence_frames(tmp_path)) == 10_000


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-1", "paper-2"])
def test_probe_loop_on_images_from_perturbed_starts(scenario):
    """The join of the two crossings is where the image loop used to fail (a merged pair
    following a miscalibrated model): four starts perturbed by 3 deg / 5 mm (std) must each
    converge on the true crossings without an identity switch."""
    import dataclasses

    import numpy as np
    import pinocchio as pin

    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    rng = np.random.default_rng(0)
    for i in range(4):
        sc = load_probe_scenario(scenario)
        start = sc.start * pin.SE3(pin.exp3(rng.normal(0, 0.03, 3)), rng.normal(0, 0.005, 3))
        res, _ = run_probe_servo(dataclasses.replace(sc, start=start), "images")
        assert res["converged"] and res["final_true_error_px"] <= 1.5, (i, res)
        assert res["id_switches"] == 0, (i, res)
