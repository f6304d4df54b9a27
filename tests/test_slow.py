"""Long runs (``pytest -m slow``): not part of the default suite."""
import pytest

from pipeline.bench import _rss_mb
from pipeline.sequence import SequenceWriter, iter_sequence_frames
from render import Renderer, load_scenario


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
