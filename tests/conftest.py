"""Shared fixtures. Real lidar files in ../shared/data are optional: tests using them skip when absent.

Session fixtures build each world, store and checkpoint that several modules use once per pytest process (once
per worker under pytest-xdist). They are read-only: a test or module that writes to a store works on a copy
(``_buildtools.copy_store``), and each shared store is checked unchanged at the end of the session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

#: The budgets of the completion modules' store (tiny: each completion well under a second).
N_COND = 150


def pytest_configure(config) -> None:
    """The commands' rich consoles are made when ``pipelines`` is first imported and keep for good a COLUMNS
    (or LINES) found in the environment then; without one they size each print from the terminal or from the
    COLUMNS a test hands to ``CliRunner.invoke(..., env=...)``. pytest-xdist workers start with COLUMNS=80 and
    LINES=24: drop them (and a caller's), so wide tables print as wide in a worker as in a serial run.

    Under pytest-xdist, torch's intra-op threads split the cores between the workers (two workers on two cores:
    one thread each) rather than each worker spinning up a thread per core."""
    for name in ("COLUMNS", "LINES"):
        os.environ.pop(name, None)
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        import torch

        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        torch.set_num_threads(max(1, cores // int(workers)))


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

    root = generate_world(tmp_path_factory.mktemp("synth_world"),
                          SynthConfig(sequences=["00"], n_scans=8, n_azimuth=512, seed=0))
    with _unchanged(root):
        yield root


def _build_store(tmp_path_factory, world: Path, name: str, **budgets) -> Path:
    """``world`` built into a new folder ``name`` of the session's temporary folder with these budgets."""
    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    path = tmp_path_factory.mktemp(name) / "st.zarr"
    build(world, path, config=BuildConfig(**budgets))
    return path


@pytest.fixture(scope="session")
def kill_world(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(root, build config file, reference store): a 16-scan tiny world (6000 points a scan, _buildtools), its
    SMALL budgets as a ``-c`` file and a clean synchronous build of it. What the kill/resume and fault tests
    interrupt, resume and compare with; read-only."""
    import yaml
    from _buildtools import SMALL, tiny_world

    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    base = tmp_path_factory.mktemp("kill_world")
    root = tiny_world(base / "data", n_scans=16, n_points=6000)
    cfg = base / "build.yaml"
    cfg.write_text(yaml.safe_dump(SMALL))
    ref = base / "ref.zarr"
    build(root, ref, config=BuildConfig(**SMALL), scheduler="synchronous")
    with _unchanged(root), _unchanged(ref), _unchanged(cfg):
        yield root, cfg, ref


@pytest.fixture(scope="session")
def completion_store(tmp_path_factory, synth_world) -> Path:
    """``synth_world`` built with the completion modules' budgets (150 scan points, 1500 GT, 100 disc points).
    Read-only: a test that writes runs completes a ``copy_store`` of it."""
    path = _build_store(tmp_path_factory, synth_world, "completion_store", n_scan=N_COND, n_gt=1500, n_disc=100)
    with _unchanged(path):
        yield path


@pytest.fixture(scope="session")
def tiny_diffusion(tmp_path_factory, completion_store) -> str:
    """A 1-step tiny diffusion model (150 condition points, 1500 start points) trained on the first two samples
    of ``completion_store``; the path of its checkpoint (read-only)."""
    from lidpm_data.store import open_store
    from lidpm_model.training import TrainConfig, train

    st = open_store(completion_store)
    samples = [(st.read_samples(*k)["scan"], st.read_samples(*k)["gt"]) for k in st.scan_keys()[:2]]
    res = train(TrainConfig(preset="tiny", max_steps=1, n_points=N_COND * 10, n_cond=N_COND), samples,
                tmp_path_factory.mktemp("tiny_diffusion"))
    with _unchanged(res.checkpoint):
        yield str(res.checkpoint)


@pytest.fixture(scope="session")
def training_store(tmp_path_factory, synth_world) -> Path:
    """``synth_world`` built with the training CLI modules' budgets (100 scan points, 1000 GT, 100 disc points);
    read-only (training only reads a store)."""
    path = _build_store(tmp_path_factory, synth_world, "training_store", n_scan=100, n_gt=1000, n_disc=100)
    with _unchanged(path):
        yield path


class _unchanged:
    """Around a session fixture's value: fails the session's teardown when a test changed the content of, added or
    removed a file under ``path`` (a shared fixture must stay what every later test expects)."""

    def __init__(self, path) -> None:
        self.path = Path(path)

    def _listing(self) -> dict[str, str]:
        import hashlib

        files = [self.path] if self.path.is_file() else sorted(p for p in self.path.rglob("*") if p.is_file())
        return {str(p): hashlib.sha1(p.read_bytes()).hexdigest() for p in files}

    def __enter__(self):
        self.before = self._listing()

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            after = self._listing()
            changed = sorted(k for k in after.keys() | self.before.keys() if after.get(k) != self.before.get(k))
            assert not changed, f"a test changed the shared, read-only {self.path}: {changed[:5]}"


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small problems: one intra-op thread is as fast and does not stall when the 2 cores are shared.
    Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
