"""``usvs bench render``: renderer speed, speckle statistics and memory on one scenario."""
from __future__ import annotations

import time

import numba
import numpy as np

from usvs.pipeline.bench.machine import CpuSteal, rss_mb

__all__ = ["bench_render", "RENDER_TARGET_FPS"]

RENDER_TARGET_FPS = 200.0
#: in-plane probe motion (px, column/row) under which the speckle shift is measured
PROBE_MOVE_PX = (7.0, 5.0)
_WARMUP_FRAMES = 3  # rendered before the timing: caches and allocations settle


def speckle_snr(envelope: np.ndarray, truth, exclude_px: int = 25) -> float:
    """Mean / std of the envelope over the upper two thirds of the image, away from reflectors."""
    h, w = envelope.shape
    mask = np.zeros((h, w), bool)
    mask[h // 20: 2 * h // 3, w // 20: w - w // 20] = True
    for t in truth:
        if np.isfinite(t.x_px) and np.isfinite(t.y_px):
            r, c = int(round(t.y_px)), int(round(t.x_px))
            mask[max(r - exclude_px, 0): r + exclude_px, max(c - exclude_px, 0): c + exclude_px] = False
    vals = envelope[mask].astype(np.float64)
    return float(vals.mean() / vals.std())


def speckle_shift_px(renderer, wMs, shift_px=PROBE_MOVE_PX) -> np.ndarray:
    """The speckle's measured shift (px, column/row) when the probe moves in its plane by
    ``shift_px``: sub-pixel phase correlation (scikit-image) of the two frames' envelopes over the
    image's central half.  World-fixed speckle moves with the tissue: the answer is ``-shift_px``."""
    import pinocchio as pin
    from skimage.registration import phase_cross_correlation

    step = np.array([shift_px[0] * renderer.probe.pixel_size_m[0], shift_px[1] * renderer.probe.pixel_size_m[1], 0.0])
    a = renderer.render(wMs, 0, with_envelope=True).envelope
    b = renderer.render(wMs * pin.SE3(np.eye(3), step), 0, with_envelope=True).envelope
    h, w = a.shape
    win = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    shift, _, _ = phase_cross_correlation(a[win], b[win], upsample_factor=20)  # (rows, cols): b = a moved by -shift
    return -np.array([shift[1], shift[0]])


def bench_render(scene: str = "strings", frames: int = 200, progress: bool = True) -> dict:
    """Time the renderer on ``scene`` with a tissue speckle background (single process)."""
    from tqdm import tqdm

    from usvs.render import Renderer, load_scenario

    sc = load_scenario(scene, medium="tissue")
    t_init = time.perf_counter()
    renderer = Renderer(sc.probe, sc.scene)
    init_s = time.perf_counter() - t_init
    for i in range(_WARMUP_FRAMES):
        renderer.render(sc.motion.pose(i), i)
    rss0 = rss_mb()
    times = np.empty(frames)
    n_path = max(sc.motion.n_frames_hint(), 1)
    renderer.reset_stage_times()
    with CpuSteal() as steal:
        for i in tqdm(range(frames), desc="bench render", unit="frame", disable=not progress, leave=False):
            pose = sc.motion.pose(i % n_path)
            t0 = time.perf_counter()
            renderer.render(pose, i)
            times[i] = time.perf_counter() - t0
    rss1 = rss_mb()
    stage_ms = {k: 1e3 * v / frames for k, v in renderer.stage_seconds.items()}
    frame = renderer.render(sc.motion.pose(0), 0, with_envelope=True)
    shift = speckle_shift_px(renderer, sc.motion.pose(0), PROBE_MOVE_PX)
    med = float(np.median(times))
    return {
        "bench": "render",
        "scene": sc.name,
        "medium": sc.scene.medium.name,
        "image_size": [sc.probe.width_px, sc.probe.height_px],
        "frames": int(frames),
        "threads": int(numba.get_num_threads()),
        "fps": 1.0 / med,
        "ms_per_frame": 1e3 * med,
        "ms_per_frame_p95": 1e3 * float(np.percentile(times, 95)),
        # the fastest frame: what the code does when the shared host leaves it alone (the median,
        # the figure the target is set on, moves with the host's load on caches and memory)
        "ms_per_frame_min": 1e3 * float(times.min()),
        "stage_ms_per_frame": stage_ms,  # mean wall time of each stage (usvs.render.bmode.STAGES)
        "target_fps": RENDER_TARGET_FPS,
        "ratio_to_target": (1.0 / med) / RENDER_TARGET_FPS,
        "cpu_steal_fraction": steal.fraction,
        "speckle_snr": speckle_snr(frame.envelope, frame.truth),
        # the speckle under an in-plane probe motion: it moves with the tissue, by minus the motion
        "speckle_shift_px": shift.tolist(),
        "speckle_shift_error_px": float(np.hypot(*(shift + np.array(PROBE_MOVE_PX)))),
        "init_seconds": init_s,
        "memory_growth_mb": rss1 - rss0,
        "beam_grid": list(renderer.grid_shape),
        "scatterer_cell_m": renderer.cell_m,
    }
