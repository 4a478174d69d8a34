"""The fault suite: what a demanding user does to a store and the commands, and what must hold afterwards.

- two writers on one store: the second is refused in one line naming the holder; the store ends up equal to
  a clean build;
- ``kill -9`` of build, complete and resample: no process left behind, and a rerun gives what an
  uninterrupted run gives (resample keeps its finished scans);
- a full disk (a small tmpfs where the machine allows mounting one, and an injected ``ENOSPC``): one line
  naming the path and the errno, exit 2, nothing zarr trips over, and a rerun after freeing space is exact;
- object storage (a local S3 server): stopped mid-build for longer than the client's timeouts, then resumed
  (the build waits it out, or stops in one line, exit 2; a rerun is exact either way), and connections
  dropped before and after the server applied a request (retried; the store is exact);
- truncated or header-overcounting .ply / .pcd and truncated .bin files: refused with exit 2;
- a few hundred seeded mutations of every readable format: read exactly or refused in one line, silently,
  in-process and through ``resample`` / ``check``;
- one-line messages (no traceback, never torch's ``weights_only=False`` advice) for the cases users hit.

Small synthetic worlds, few kill points, every wait bounded.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import psutil
import pytest
from _buildtools import SMALL, assert_same_store, store_arrays
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from lidpm_data.store import open_store
from lidpm_data.store.lock import LOCK_NAME, StoreLocked, holder, writer_lock
from pipelines.cli import app

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "COLUMNS": "200", "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def _cli(*args: str, env: dict | None = None):
    return CliRunner().invoke(app, list(args), env={"COLUMNS": "200", **(env or {})})


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipelines", *args]


def _error_line(output) -> str:
    """What a refused command printed on stderr (``output``: a CliRunner result or text): exactly one
    non-empty line, starting with 'error:'."""
    output = getattr(output, "stderr", output)
    lines = [ln for ln in output.splitlines() if ln.strip()]
    assert len(lines) == 1, output
    assert lines[0].startswith("error:"), output
    assert "Traceback" not in output
    return lines[0]


def _wait_for(cond, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"exited {proc.returncode} first: {proc.stderr.read().decode()[-2000:]}")
        if time.time() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(0.01)


def _kill_tree_and_check(proc: subprocess.Popen, grace: float = 6.0) -> int:
    """SIGKILL the command (only the command: its workers must go by themselves); returns how many workers
    it had. Fails when any of them is still alive ``grace`` seconds later."""
    children = psutil.Process(proc.pid).children(recursive=True)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    _, alive = psutil.wait_procs(children, timeout=grace)
    leaked = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    for p in leaked:  # do not leak into the rest of the suite
        p.kill()
    assert not leaked, f"workers left behind after kill -9: {[p.pid for p in leaked]}"
    return len(children)


def _done(path: Path) -> bool:
    return path.is_file() and '"done"' in path.read_text()


def _recorded(store: Path, stage: str, i: int) -> bool:
    """Whether the driver has written scan ``i``'s record of ``stage`` (store format 2: records/STAGE)."""
    from _buildtools import read_records

    return bool(read_records(store, "00", stage).get(f"{i:06d}", {}).get("done"))


@pytest.fixture(scope="module")
def world(kill_world):
    """The session's 16-scan tiny world, its build config and a clean reference store (read-only)."""
    return kill_world


# ----------------------------------------------------------------------------- one writer per store
def test_lock_is_exclusive_names_the_holder_and_dies_with_it(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    code = ("import sys, time\nfrom lidpm_data.store.lock import writer_lock\n"
            f"with writer_lock({str(folder)!r}, 'holder-cmd'):\n    print('held', flush=True)\n    time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"held"
        with pytest.raises(StoreLocked) as info:
            with writer_lock(folder, "second"):
                pass
        msg = str(info.value)
        assert f"pid {proc.pid}" in msg and "holder-cmd" in msg and " since " in msg and str(folder) in msg
        assert len(msg.splitlines()) == 1
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    with writer_lock(folder, "after"):  # the kernel released the dead holder's lock: no stale lock
        assert holder(folder)["command"] == "after"
    assert holder(folder) == {}
    import zarr

    zarr.open_group(str(folder), mode="a")  # the folder as a store root
    with warnings.catch_warnings():  # the lock node is a zarr group: no "not recognized" warnings
        warnings.simplefilter("error")
        assert [n for n, _ in zarr.open_group(str(folder), mode="r").groups()] == [LOCK_NAME]


@pytest.mark.slow
def test_two_concurrent_builds_one_refused_store_equals_a_clean_build(world, tmp_path):
    root, cfg, ref = world
    out = tmp_path / "s.zarr"
    first = subprocess.Popen(_cmd("build", str(root), str(out), "-c", str(cfg), "--scheduler", "synchronous"),
                             cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait_for(lambda: _recorded(out, "raw", 1), first)
    for args in (("build", str(root), str(out), "-c", str(cfg)),  # the same build again, and a --force one
                 ("build", str(root), str(out), "-c", str(cfg), "--force", "raw")):
        res = _cli(*args)
        assert res.exit_code == 2, res.output
        line = _error_line(res)
        assert "another writer" in line and f"pid {first.pid}" in line and "lidpm-data build" in line
    assert first.wait(timeout=300) == 0, first.stderr.read().decode()
    assert_same_store(ref, out)
    st = open_store(out)
    for i in range(st.n_scans("00")):  # every scan readable, as it would be after a clean build
        assert st.read_samples("00", i)["gt"].shape == (SMALL["n_gt"], 3)


def test_a_refused_writer_changes_nothing(world, tmp_path):
    root, cfg, ref = world
    out = tmp_path / "s.zarr"
    shutil.copytree(ref, out)
    with writer_lock(out, "someone else"):
        lock_pid = os.getpid()
        code = (f"from pipelines.build import build\nbuild({str(root)!r}, {str(out)!r}, force=['raw'])\n")
        res = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=120)
        assert res.returncode != 0 and f"pid {lock_pid}" in res.stderr and "someone else" in res.stderr
    assert_same_store(ref, out)


def test_file_completion_takes_its_output_folders_lock(tmp_path):
    """``complete FILES --out OUT`` writes under OUT's writer lock: a second writer is refused in one line
    before any work, and OUT is left as it was."""
    from lidpm_data.formats.pointio import Cloud, write_cloud

    rng = np.random.default_rng(1)
    scan = write_cloud(tmp_path / "scan.ply", Cloud(rng.uniform(-20, 20, (3000, 3)).astype(np.float32)))
    out = tmp_path / "out"
    out.mkdir()
    with writer_lock(out, "someone else"):
        res = subprocess.run(_cmd("complete", str(scan), "--out", str(out)), env=ENV, capture_output=True, text=True,
                             timeout=300)
        assert res.returncode == 2, res.stderr
        assert f"pid {os.getpid()}" in res.stderr and "someone else" in res.stderr and "another writer" in res.stderr
    assert [p.name for p in out.iterdir()] == [LOCK_NAME]  # nothing written


# ----------------------------------------------------------------------------- object storage: stalls and drops
@pytest.fixture
def s3_server(tmp_path):
    """(endpoint, the server's process, s3fs filesystem) of a local S3 server of this test alone."""
    pytest.importorskip("s3fs")
    pytest.importorskip("moto")
    import s3fs
    from _s3tools import moto_process, s3_env

    with pytest.MonkeyPatch.context() as mp, moto_process(tmp_path) as (endpoint, server):
        for k, v in s3_env().items():
            mp.setenv(k, v)
        fs = s3fs.S3FileSystem(endpoint_url=endpoint, skip_instance_cache=True)
        fs.mkdir("lidpm")
        yield endpoint, server, fs


def _s3_copy(fs, key: str, local: Path) -> Path:
    fs.invalidate_cache()
    fs.get(f"{key}/", str(local) + "/", recursive=True)
    return local


#: Client settings of the stall test and how long the server stays stopped: timeouts far shorter than the
#: stall; "gives-up" also without botocore's retries, and the server stays stopped until the build gives up.
_STALL_CLIENTS = {"waited-out": ({"connect_timeout": 2, "read_timeout": 2}, 10.0),
                  "gives-up": ({"connect_timeout": 1, "read_timeout": 1,
                                "retries": {"mode": "standard", "max_attempts": 1}}, 180.0)}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(_STALL_CLIENTS))
def test_stalled_object_store_mid_build_then_an_exact_rerun(world, tmp_path, s3_server, case):
    """The local S3 server stopped (SIGSTOP) in the middle of crop + sample for longer than the client's
    timeouts, then resumed (SIGCONT). With the retries the stall is waited out and the build finishes; with
    too few it stops with one line naming the store and the error, exit 2. Either way a rerun gives a store
    identical to a local build, and nothing prints a traceback."""
    from _s3tools import s3_env

    root, cfg, ref = world
    endpoint, server, fs = s3_server
    client, stall = _STALL_CLIENTS[case]
    opts = json.dumps({"endpoint_url": endpoint, "config_kwargs": client})
    url = "s3://lidpm/stalled.zarr"
    cmd = _cmd("build", str(root), url, "-c", str(cfg), "--scheduler", "synchronous", "--storage-options", opts)
    env = {**ENV, **s3_env(), "LIDPM_RECORD_FLUSH_SECONDS": "0"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def crops() -> int:
        fs.invalidate_cache()
        try:
            return len(json.loads(fs.cat_file("lidpm/stalled.zarr/sequences/00/records/crop/zarr.json")
                                  )["attributes"]["scans"])
        except (FileNotFoundError, ValueError, KeyError):
            return 0

    t0 = time.time()
    while crops() < 3 and proc.poll() is None and time.time() - t0 < 240:
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[1]
    os.kill(server.pid, signal.SIGSTOP)
    t0 = time.time()
    try:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=stall)
    finally:
        os.kill(server.pid, signal.SIGCONT)
    stalled = time.time() - t0
    out, err = proc.communicate(timeout=300)
    assert "Traceback" not in out + err
    if case == "waited-out":
        assert proc.returncode == 0, err
    else:
        assert proc.returncode == 2, out + err
        assert stalled < stall  # it gave up while the server was stopped
        line = _error_line(err)
        assert url in line and "storage error" in line and "run the command again" in line
        assert endpoint not in line and "127.0.0.1" not in line
    rerun = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "Traceback" not in rerun.stdout + rerun.stderr
    if case == "waited-out":
        assert "nothing to do" in rerun.stdout
    assert_same_store(ref, _s3_copy(fs, "lidpm/stalled.zarr", tmp_path / "copy.zarr"), sources=False)


@pytest.mark.slow
def test_dropped_connections_are_retried_and_the_store_is_exact(world, tmp_path, s3_server):
    """Every 6th request to the store loses its connection, half of them after the server applied it (the
    answer lost): the client's retries carry the build (writer lock included) to a store identical to a
    local build."""
    from _s3tools import s3_env, s3_proxy

    root, cfg, ref = world
    endpoint, _, fs = s3_server
    with s3_proxy(endpoint, drop_every=6) as (proxy, counts):
        res = subprocess.run(_cmd("build", str(root), "s3://lidpm/dropped.zarr", "-c", str(cfg), "--scheduler",
                                  "synchronous", "--storage-options", json.dumps({"endpoint_url": proxy})),
                             cwd=ROOT, env={**ENV, **s3_env()}, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    assert counts["dropped"] >= 10, counts
    assert_same_store(ref, _s3_copy(fs, "lidpm/dropped.zarr", tmp_path / "copy.zarr"), sources=False)
    from lidpm_data.storage import Location
    from lidpm_data.store.lock import lock_state

    assert lock_state(Location("s3://lidpm/dropped.zarr", {"endpoint_url": endpoint})) == {
        "kind": "conditional-put", "writer": {}}


# ----------------------------------------------------------------------------- kill -9: no orphans, exact resume
@pytest.mark.slow
@pytest.mark.parametrize("kill_at", ["raw", "sample"])
def test_kill_build_with_process_workers(world, tmp_path, kill_at):
    root, cfg, ref = world
    out = tmp_path / "k.zarr"
    cmd = _cmd("build", str(root), str(out), "-c", str(cfg), "--scheduler", "processes", "--workers", "2")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait_for(lambda: _recorded(out, kill_at, 2), proc)
    assert _kill_tree_and_check(proc) >= 1  # it did run process workers, and none survived it
    res = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert_same_store(ref, out)


@pytest.fixture(scope="module")
def sampled(world, tmp_path_factory):
    """The reference store with a completion run 'ref' of scans 0-2 (synchronous; DDPM from t0 = 3: the
    cheapest sampler, and no diffusers import in every process)."""
    from pipelines.complete import CompleteConfig, default_checkpoint, resolve_refine, run_completion

    _, _, ref = world
    store = tmp_path_factory.mktemp("complete") / "c.zarr"
    shutil.copytree(ref, store)
    cfg = CompleteConfig(checkpoint=default_checkpoint(), sampler="ddpm", t0=3, refine=resolve_refine(None, None))
    run_completion(store, cfg, run_name="ref", scans={0, 1, 2}, scheduler="synchronous")  # the command's defaults
    return store


@pytest.mark.slow
def test_kill_complete_with_process_workers(sampled):
    store = sampled
    cmd = _cmd("complete", str(store), "--run", "k", "--scans", "0-2", "--sampler", "ddpm", "--t0", "3",
               "--scheduler", "processes", "--workers", "2")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait_for(lambda: any(_done(p) for p in (store / "runs/k/00").glob("*/zarr.json")), proc, timeout=240)
    assert _kill_tree_and_check(proc) >= 2
    rerun = cmd[:cmd.index("--scheduler")] + ["--scheduler", "synchronous"]  # results do not depend on it
    res = subprocess.run(rerun, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    st = open_store(store)
    assert st.run_keys("k") == st.run_keys("ref") == [("00", i) for i in range(3)]
    for s, i in st.run_keys("ref"):
        np.testing.assert_array_equal(st.read_run("k", s, i), st.read_run("ref", s, i))


def _tree_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and LOCK_NAME not in p.parts}


@pytest.mark.slow
@pytest.mark.parametrize("kill_after", [3, 11])
def test_kill_resample_resumes_keeping_finished_scans(world, tmp_path, kill_after):
    root, _, _ = world
    ref_out, out = tmp_path / "ref", tmp_path / "out"
    args = ("resample", str(root), "--sensor", "16beam")
    assert _cli(*args, "--out", str(ref_out)).exit_code == 0
    proc = subprocess.Popen(_cmd(*args, "--out", str(out)), cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    done_dir = out / ".resample-tmp/00/.done"
    _wait_for(lambda: done_dir.is_dir() and len(list(done_dir.glob("*.json"))) >= kill_after, proc)
    _kill_tree_and_check(proc)
    done = {p.stem for p in done_dir.glob("*.json")}  # a scan whose done record is missing is done again
    kept = {p.stem: p.stat().st_ino for p in (out / ".resample-tmp/00/velodyne").glob("*.bin") if p.stem in done}
    assert len(kept) >= kill_after
    res = _cli(*args, "--out", str(out))
    assert res.exit_code == 0, res.output
    assert not list(out.glob(".resample-tmp*"))  # the temporary folder is gone
    velo = out / "sequences/00/velodyne"
    for stem, ino in kept.items():  # finished scans were kept, not recomputed
        assert (velo / f"{stem}.bin").stat().st_ino == ino
    got, want = _tree_files(out), _tree_files(ref_out)
    assert got.keys() == want.keys()
    for k in want:
        if k.endswith("resample.json"):
            continue  # names its output folder
        assert got[k] == want[k], k


# ----------------------------------------------------------------------------- disk full
def _mount_tmpfs(path: Path, size_kb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    try:
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                             capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):  # no mount(8) here
        return False
    return res.returncode == 0


def _no_partial_nodes(store: Path) -> None:
    """Every folder of the store is a zarr node or lies inside an array; zarr lists the store without a
    warning."""
    for d in [store, *[p for p in store.rglob("*") if p.is_dir()]]:
        inside_array = any((a / "zarr.json").is_file() and '"array"' in (a / "zarr.json").read_text()
                           for a in d.parents if a.is_relative_to(store))
        assert inside_array or (d / "zarr.json").is_file(), d
    assert not list(store.rglob("*.partial*"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        store_arrays(store)


def _store_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


@pytest.mark.parametrize("how", ["tmpfs", "injected"])
def test_disk_full_one_line_nothing_half_written_then_exact_resume(world, tmp_path, monkeypatch, how):
    root, cfg, ref = world
    if how == "tmpfs":
        disk = tmp_path / "disk"
        # a tmpfs of ~60 % of the finished store (tmpfs counts whole 4 KiB pages per file)
        pages = sum((p.stat().st_size + 4095) // 4096 for p in ref.rglob("*") if p.is_file())
        if os.geteuid() != 0 or not _mount_tmpfs(disk, max(64, pages * 4 * 6 // 10)):
            pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
        out = disk / "s.zarr"
        try:
            res = _cli("build", str(root), str(out), "-c", str(cfg), "--scheduler", "synchronous")
            assert res.exit_code == 2, res.output
            line = _error_line(res)
            assert "ENOSPC" in line and str(out) in line
            _no_partial_nodes(out)
            subprocess.run(["mount", "-o", "remount,size=64m", str(disk)], check=True)  # space freed
            res = _cli("build", str(root), str(out), "-c", str(cfg), "--scheduler", "synchronous")
            assert res.exit_code == 0, res.output
            assert_same_store(ref, out)
        finally:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)
        return
    out = tmp_path / "s.zarr"
    real = Path.write_bytes
    calls = {"n": 0}

    def full_after_a_while(self, data):  # the disk fills up during the crop/sample stages
        calls["n"] += 1
        if calls["n"] > 40:  # of ~54 in this build (store format 2): during the sample stage
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full_after_a_while)
    res = _cli("build", str(root), str(out), "-c", str(cfg), "--scheduler", "synchronous")
    monkeypatch.setattr(Path, "write_bytes", real)
    assert res.exit_code == 2, res.output
    line = _error_line(res)
    assert "ENOSPC" in line and str(out) in line
    _no_partial_nodes(out)
    res = _cli("build", str(root), str(out), "-c", str(cfg), "--scheduler", "synchronous")
    assert res.exit_code == 0, res.output
    assert_same_store(ref, out)


def test_permission_and_read_only_errors_are_one_line(world, tmp_path, monkeypatch):
    root, cfg, _ = world
    real = Path.mkdir

    def refuse(self, *a, **kw):
        if self.name == "c.zarr":
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", refuse)
    res = _cli("build", str(root), str(tmp_path / "c.zarr"), "-c", str(cfg))
    assert res.exit_code == 2
    assert "EROFS" in _error_line(res) and "c.zarr" in res.output


# ----------------------------------------------------------------------------- truncated point-cloud files
def _cloud_files(tmp_path: Path) -> dict[str, Path]:
    from lidpm_data.formats.pointio import Cloud, write_cloud

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-20, 20, (3000, 3)).astype(np.float32)
    return {s: write_cloud(tmp_path / f"scan{s}", Cloud(xyz, rng.random(3000).astype(np.float32)))
            for s in (".ply", ".pcd", ".bin")}


@pytest.mark.parametrize("suffix, damage", [(".ply", "truncated"), (".pcd", "truncated"), (".bin", "truncated"),
                                            (".ply", "overcount"), (".pcd", "overcount")])
def test_damaged_cloud_files_are_refused(tmp_path, suffix, damage):
    path = _cloud_files(tmp_path)[suffix]
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) * 2 // 3 + 3])
    else:
        key = b"element vertex 3000" if suffix == ".ply" else b"POINTS 3000"
        new = key.replace(b"3000", b"6000")
        data = data.replace(key, new).replace(b"WIDTH 3000", b"WIDTH 6000")
        path.write_bytes(data)
    out = tmp_path / "out"
    res = _cli("resample", str(path), "--sensor", "32beam", "--out", str(out))
    assert res.exit_code == 2, res.output
    assert str(path) in _error_line(res)
    assert not out.exists()  # nothing half-written
    res = _cli("evaluate", str(path), str(path))
    assert res.exit_code == 2 and str(path) in _error_line(res)


# ----------------------------------------------------------------------------- one-line messages
# ----------------------------------------------------------------------------- fuzzed readers
def _read_case(fmt: str, path: Path):
    """(result or None, DataError or None, text written to the terminal, warnings) of reading one file."""
    from _fuzz import fd_output

    from lidpm_data.formats import kitti
    from lidpm_data.formats.pointio import read_cloud

    result = error = None
    with warnings.catch_warnings(record=True) as caught, fd_output() as out:
        warnings.simplefilter("always")
        try:
            result = kitti.read_label(path) if fmt == "label" else read_cloud(path)
        except DataError as exc:
            error = exc
    return result, error, out[0], [str(w.message) for w in caught]


@pytest.mark.parametrize("seed", [0, 1])
def test_fuzzed_cloud_files_are_read_exactly_or_refused_in_one_line(tmp_path, seed):
    """A few hundred damaged copies of small valid .bin / .label / .npy / .ply (binary, ascii) / .pcd (binary,
    ascii, compressed) files, read in-process: each is refused with one DataError line naming the file, or
    accepted with exactly what the file encodes (x, y, z against an independent ``struct`` / ``float``
    decoding, or open3d's reader where that one does not decode the file); never another exception, a
    warning, a hang (a watchdog kills a case after 30 s) or a library's message on the terminal."""
    import faulthandler

    from _fuzz import FORMATS, base_files, mutate, reference_xyz

    rng = np.random.default_rng(seed)
    bases = base_files(tmp_path / "base", rng)
    outcome = {"accepted": 0, "refused": 0}
    for fmt, base in bases.items():
        data0 = base.read_bytes()
        for k in range(25):
            data, what = mutate(data0, rng)
            path = tmp_path / f"{fmt}-{k}{FORMATS[fmt]}"
            path.write_bytes(data)
            case = f"{fmt} case {k} ({what})"
            faulthandler.dump_traceback_later(30, exit=True)
            try:
                result, error, printed, caught = _read_case(fmt, path)
            finally:
                faulthandler.cancel_dump_traceback_later()
            assert printed == "" and caught == [], (case, printed, caught)
            if error is not None:
                assert str(path) in str(error) and "\n" not in str(error), (case, str(error))
                outcome["refused"] += 1
                continue
            outcome["accepted"] += 1
            if fmt == "bin":
                np.testing.assert_array_equal(result.as_kitti(), np.frombuffer(data, np.float32).reshape(-1, 4))
            elif fmt == "label":
                np.testing.assert_array_equal(result, np.frombuffer(data, np.uint32))
            elif fmt == "npy":
                import io

                np.testing.assert_array_equal(result.xyz, np.load(io.BytesIO(data))[:, :3].astype(np.float32))
            else:
                status, ref = reference_xyz(data)
                assert status != "invalid", (case, ref)
                if status == "unknown":  # e.g. compressed PCD: open3d's reader, when it reads it without a word
                    import open3d as o3d
                    from _fuzz import fd_output

                    with fd_output() as o3d_out:
                        pcd = o3d.t.io.read_point_cloud(str(path))
                    if o3d_out[0].strip() or "positions" not in pcd.point:
                        continue
                    ref = pcd.point.positions.numpy()
                np.testing.assert_array_equal(result.xyz, ref, err_msg=case)
            assert np.isfinite(result.xyz if fmt != "label" else result.astype(float)).all()
    assert outcome["accepted"] >= 20 and outcome["refused"] >= 100, outcome  # both sides were exercised


def test_fuzzed_files_through_resample_and_check(tmp_path):
    """Damaged files through the commands: ``resample FILE`` and ``check TREE`` exit 0, or 2 with one line on
    stderr naming the file; nothing else on the terminal (no traceback, no open3d / RPly / numpy message).
    In-process under a file-descriptor capture, and three cases as real processes."""
    from _fuzz import FORMATS, base_files, fd_output, mutate

    from lidpm_data.formats import kitti

    rng = np.random.default_rng(7)
    bases = base_files(tmp_path / "base", rng, n=400)
    noise = ("Traceback", "RPly", "Open3D", "Warning", "warning")
    cases = []
    for fmt in ("ply-binary", "ply-ascii", "pcd-binary", "pcd-ascii", "pcd-compressed", "npy", "bin"):
        for k in range(3):
            data, what = mutate(bases[fmt].read_bytes(), rng) if k else (bases[fmt].read_bytes(), "valid")
            path = tmp_path / "in" / f"{fmt}-{k}{FORMATS[fmt]}"
            path.parent.mkdir(exist_ok=True)
            path.write_bytes(data)
            cases.append((["resample", str(path), "--sensor", "16beam", "--out", str(tmp_path / f"o-{fmt}-{k}")],
                          path, what))
    for k in range(4):  # a SemanticKITTI tree with a damaged scan or label
        root = tmp_path / f"tree{k}"
        pts = rng.normal(0, 10, (400, 4)).astype(np.float32)
        lab = rng.integers(0, 260, 400).astype(np.uint32)
        kitti.write_sequence(root, "00", [pts, pts], [lab, lab], lidar_pose=np.stack([np.eye(4)] * 2))
        target = root / "sequences/00" / ("velodyne/000001.bin" if k % 2 else "labels/000001.label")
        data, what = mutate(target.read_bytes(), rng)
        target.write_bytes(data)
        cases.append((["check", str(root)], target, what))
    for args, path, what in cases:
        with fd_output() as out:
            res = _cli(*args)
        printed = out[0] + res.stdout + (res.stderr or "")
        assert res.exit_code in (0, 2), (args, what, printed)
        assert not any(word in printed for word in noise), (args, what, printed)
        if res.exit_code == 2:
            line = _error_line(res)
            assert str(path) in line or path.name in line, (what, line)
    for args, _, what in cases[1::9][:3]:  # real processes: what C libraries print reaches the terminal
        proc = subprocess.run(_cmd(*args), env=ENV, capture_output=True, text=True, timeout=300)
        assert proc.returncode in (0, 2), (args, what, proc.stderr)
        assert not any(word in proc.stdout + proc.stderr for word in noise), (args, what, proc.stdout, proc.stderr)
        if proc.returncode == 2:
            _error_line(proc.stderr)


def test_messages_are_one_line_naming_the_file(world, tmp_path):
    root, cfg, ref = world
    cases = []
    sensor = tmp_path / "bad_sensor.yaml"
    sensor.write_text("name: x\nelevation_deg: [1, 2\n n_azimuth: 3\n")
    cases.append((("resample", str(root), "--sensor", str(sensor), "--out", str(tmp_path / "o1")), str(sensor)))
    sensor2 = tmp_path / "bad_fields.yaml"
    sensor2.write_text("elevation_deg: [1, 0]\nn_azimuth: -5\nmax_range: nope\n")
    cases.append((("resample", str(root), "--sensor", str(sensor2), "--out", str(tmp_path / "o2")), str(sensor2)))
    bad_cfg = tmp_path / "bad.yaml"
    bad_cfg.write_text("n_scan: -3\nn_gt: [1]\n")
    cases.append((("build", str(root), str(tmp_path / "b.zarr"), "-c", str(bad_cfg)), str(bad_cfg)))
    regular = tmp_path / "file.zarr"
    regular.write_text("x")
    cases.append((("info", str(regular)), "is a file"))
    npy = tmp_path / "gt.npy"
    np.save(npy, np.zeros((10, 3), np.float32))
    cases.append((("evaluate", str(ref), str(npy)), "--run"))
    empty = tmp_path / "empty"
    shutil.copytree(root, empty)
    (empty / "sequences/00/velodyne/000004.bin").write_bytes(b"")
    (empty / "sequences/00/labels/000004.label").write_bytes(b"")
    cases.append((("check", str(empty)), "000004.bin: empty scan"))
    cases.append((("demo", "--scans", "0", "--out", str(tmp_path / "demo")), "--scans"))
    cases.append((("complete", str(ref), "--scans", "999"), "--scans 999"))
    for args, must in cases:
        t0 = time.perf_counter()
        res = _cli(*args)
        assert res.exit_code == 2, (args, res.output)
        assert must in _error_line(res), (args, res.output)
        assert time.perf_counter() - t0 < 20, args  # refused up front, not after the work
    assert not (tmp_path / "b.zarr").exists() and not (tmp_path / "demo").exists()
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_checkpoint_with_code_is_refused_without_unsafe_advice(world, tmp_path):
    import torch

    _, _, ref = world
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "lidpm-checkpoint", "x": Payload()}, evil)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(evil.read_bytes()[:40])
    for ckpt in (evil, trunc):
        res = _cli("complete", str(ref), "--scans", "0", "--checkpoint", str(ckpt), "--scheduler", "synchronous")
        assert res.exit_code == 2, res.output
        line = _error_line(res)
        assert str(ckpt) in line and "weights_only" not in line.replace(" ", "")
        assert ("refused" in line) == (ckpt == evil)
    assert not marker.exists()


@pytest.mark.parametrize("scheduler", ["bogus", "tcp://127.0.0.1:9"])
def test_bad_scheduler_is_refused_before_anything_is_written(world, tmp_path, scheduler):
    root, cfg, ref = world
    out = tmp_path / "new.zarr"
    res = _cli("build", str(root), str(out), "-c", str(cfg), "--scheduler", scheduler)
    assert res.exit_code == 2 and "--scheduler" in _error_line(res)
    assert not out.exists()
    res = _cli("complete", str(ref), "--run", "x", "--scans", "0", "--scheduler", scheduler)
    assert res.exit_code == 2 and "--scheduler" in _error_line(res)
    assert "x" not in open_store(ref).run_names()


@pytest.mark.slow
def test_tcp_scheduler_with_relative_paths_from_another_directory(world, tmp_path, monkeypatch):
    from distributed import LocalCluster

    root, cfg, ref = world
    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(root, work / "data")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        monkeypatch.chdir(work)  # the workers keep the directory they started in
        res = _cli("build", "data", "rel.zarr", "-c", str(cfg), "--scheduler", cluster.scheduler_address)
        assert res.exit_code == 0, res.output
    got, want = store_arrays(work / "rel.zarr"), store_arrays(ref)  # records name other source paths
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


def test_shell_completion_is_offered():
    res = _cli("--help")
    assert "--install-completion" in res.output and "--show-completion" in res.output


def test_store_dataerror_for_a_regular_file(tmp_path):
    f = tmp_path / "x"
    f.write_text("")
    with pytest.raises(DataError, match="is a file"):
        open_store(f)


# ----------------------------------------------------------------------------- SemanticKITTI-complete outputs
@pytest.mark.slow
def test_resampled_tree_of_a_sparse_run_is_a_standard_sequence(world, tmp_path):
    from lidpm_data.formats import kitti

    _, _, ref = world
    store = tmp_path / "s.zarr"
    shutil.copytree(ref, store)
    st = open_store(store, mode="a")
    for i in (0, 6, 11):  # a run that completed only some scans, as the demo does
        st.write_run("some", "00", i, st.read_samples("00", i)["gt"])
    out = tmp_path / "tree"
    res = _cli("resample", str(store), "--stage", "run:some", "--sensor", "32beam", "--out", str(out))
    assert res.exit_code == 0, res.output
    seq_dir = out / "sequences/00"
    assert sorted(p.stem for p in (seq_dir / "velodyne").glob("*.bin")) == ["000000", "000006", "000011"]
    poses = kitti.read_poses(seq_dir / "poses.txt")  # camera frame, one line per index up to the last
    tr = kitti.read_calib(seq_dir / "calib.txt")["Tr"]
    np.testing.assert_allclose(tr, st.calib_tr("00"), atol=1e-12)
    assert len(poses) == 12
    lidar = kitti.lidar_poses(poses, tr)
    for stem in ("000000", "000006", "000011"):
        np.testing.assert_allclose(lidar[int(stem)], st.pose("00", int(stem)), atol=1e-9)
    seq = kitti.open_sequence(out, "00")  # our own reader takes it, with each file's pose
    np.testing.assert_allclose(seq.poses[1], st.pose("00", 6), atol=1e-9)


def test_build_into_a_foreign_folder_leaves_it_untouched(world, tmp_path):
    root, cfg, _ = world
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("x")
    res = _cli("build", str(root), str(folder), "-c", str(cfg))
    assert res.exit_code == 2 and "not a lidpm store" in _error_line(res)
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]  # no lock node, no skeleton
