import os
from pathlib import Path

import numpy as np
import pytest

from usvs.render import Medium, Probe, Renderer, Scene, pose_from_rxyz_deg


def autocov_fwhm(signal_2d: np.ndarray, axis: int) -> float:
    """FWHM (samples) of the normalised autocovariance of a 2-D field along ``axis``."""
    x = signal_2d - signal_2d.mean()
    n = x.shape[axis]
    f = np.fft.rfft(x, n=2 * n, axis=axis)
    ac = np.fft.irfft(np.abs(f) ** 2, axis=axis)
    ac = ac.mean(axis=1 - axis)[:n]
    ac = ac / ac[0]
    k = int(np.argmax(ac < 0.5))
    # linear interpolation of the half-maximum crossing
    return 2.0 * (k - 1 + (ac[k - 1] - 0.5) / (ac[k - 1] - ac[k]))


@pytest.fixture(scope="session")
def tissue_renderer():
    """Homogeneous tissue, no attenuation, TGC or noise: the speckle alone."""
    probe = Probe(noise_db=-300.0, tgc_db_cm_mhz=0.0)
    scene = Scene("tissue", Medium("tissue", 0.0, 0.0, (), 1.0, 3))
    return Renderer(probe, scene)


@pytest.fixture(scope="session")
def paper_pose():
    return pose_from_rxyz_deg([-0.12, -0.08, 0.1], [-60, -160, 90])


#: where the Vulkan loader looks for installable client drivers (ICD manifests)
VULKAN_ICD_DIRS = ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d", "/usr/local/share/vulkan/icd.d")


def vulkan_driver_available() -> bool:
    """True when a Vulkan driver is installed (the headless Rerun viewer needs one)."""
    if os.environ.get("VK_ICD_FILENAMES") or os.environ.get("VK_DRIVER_FILES"):
        return True
    return any(Path(d).is_dir() and any(Path(d).glob("*.json")) for d in VULKAN_ICD_DIRS)


needs_vulkan = pytest.mark.skipif(
    not vulkan_driver_available(),
    reason="no Vulkan driver found (the headless viewer needs one: Debian's mesa-vulkan-drivers; .ci/run installs it)")
