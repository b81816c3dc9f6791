"""The one peak-memory figure of the reports, the batch records and the benchmarks."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from shert_addon.services.memory import _windows_peak_mb, peak_rss_mb


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads Linux's own count")
def test_peak_memory_is_the_kernels_high_water_mark_in_mebibytes():
    block = np.ones(64 * 2 ** 20 // 8)  # 64 MiB, touched
    status = Path("/proc/self/status").read_text()
    hwm_kib = int(next(line for line in status.splitlines() if line.startswith("VmHWM:")).split()[1])
    assert peak_rss_mb() == pytest.approx(hwm_kib / 1024, rel=0.02)
    assert peak_rss_mb() > 64
    del block


@pytest.mark.skipif(sys.platform == "win32", reason="Windows has the API")
def test_without_the_windows_api_the_peak_is_unknown_not_zero():
    assert math.isnan(_windows_peak_mb())
