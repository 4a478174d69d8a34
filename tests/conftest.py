"""Shared fixtures. Real lidar files in ../shared/data are optional: tests using them skip when absent."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not present")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synth_world(tmp_path_factory) -> Path:
    """A small synthetic SemanticKITTI root (sequence 00, 8 scans, 512 columns); see lidpm_data.synth.
    Read-only for tests: use ``synth_world / "sequences" / "00"`` and ``load_truth`` on it."""
    from lidpm_data.synth import SynthConfig, generate_world

    return generate_world(tmp_path_factory.mktemp("synth_world"),
                          SynthConfig(sequences=["00"], n_scans=8, n_azimuth=512, seed=0))


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small problems: one intra-op thread is as fast and does not stall when the 2 cores are shared.
    Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
