"""Stores and datasets on object storage: a local S3 server (moto's server mode on 127.0.0.1), the commands
on ``s3://`` URLs, and a real dask cluster (scheduler + 2 workers in separate working directories, no shared
disk) building and completing a store on S3."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from _buildtools import SMALL, assert_same_store, tiny_world
from _s3tools import KEY, ROOT, SECRET, dask_cluster, moto_server, race_writers, s3_env
from typer.testing import CliRunner

from lidpm_data.store import open_store
from lidpm_data.store.build_config import BuildConfig
from pipelines.build import build
from pipelines.cli import app

pytest.importorskip("s3fs")
pytest.importorskip("moto")


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """(endpoint, s3fs filesystem); the credentials are in this process's environment, the endpoint is not
    (commands get it through --storage-options or a config's storage: section)."""
    tmp = tmp_path_factory.mktemp("moto")
    with pytest.MonkeyPatch.context() as mp, moto_server(tmp) as endpoint:
        for k, v in s3_env().items():
            mp.setenv(k, v)
        mp.delenv("AWS_ENDPOINT_URL", raising=False)
        import s3fs

        fs = s3fs.S3FileSystem(endpoint_url=endpoint)
        fs.mkdir("lidpm")
        yield endpoint, fs


def run(*args, env=None):
    return CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "200", **(env or {})})


def _no_secrets(fs, prefix: str, endpoint: str) -> None:
    """No credential and no endpoint in any object under ``prefix``."""
    port = endpoint.rsplit(":", 1)[1]
    for path in fs.find(prefix):
        data = fs.cat_file(path)
        for secret in (KEY, SECRET, endpoint, f"127.0.0.1:{port}"):
            assert secret.encode() not in data, (path, secret)


@pytest.mark.slow
def test_build_info_resample_train_on_s3(s3, tmp_path):
    endpoint, fs = s3
    data = tiny_world(tmp_path / "data", n_scans=4, n_points=1500)
    fs.put(str(data) + "/", "lidpm/ds1/", recursive=True)
    ref = tmp_path / "ref.zarr"
    build(data, ref, config=BuildConfig(**SMALL))
    opts = json.dumps({"endpoint_url": endpoint})
    cfg = tmp_path / "build.yaml"  # the endpoint in the config's storage: section
    cfg.write_text(yaml.safe_dump({**SMALL, "storage": {"endpoint_url": endpoint}}))
    res = run("build", "s3://lidpm/ds1", "s3://lidpm/s1.zarr", "--scheduler", "synchronous", "-c", cfg)
    assert res.exit_code == 0, res.output
    assert SECRET not in res.output and endpoint not in res.output
    local = tmp_path / "copy.zarr"
    fs.get("lidpm/s1.zarr/", str(local) + "/", recursive=True)
    assert_same_store(ref, local, sources=False)
    st = open_store("s3://lidpm/s1.zarr", storage_options={"endpoint_url": endpoint})
    assert st.attrs["source_root"] == "s3://lidpm/ds1"
    assert st.scan_record("00", 1, "raw")["source"] == "s3://lidpm/ds1/sequences/00/velodyne/000001.bin"
    _no_secrets(fs, "lidpm/s1.zarr", endpoint)
    # an object count that does not grow with anything but the scans: 4 per scan for raw + crop + sample, 2 more
    # for a scan whose rings the build kept
    per_scan = [p for p in fs.find("lidpm/s1.zarr") if "/c/" in p and p.split("/")[4] in ("raw", "crop", "sample")]
    ringed = sum(st.read_rings("00", i) is not None for i in range(4))
    assert len(per_scan) == 4 * 4 + 2 * ringed
    res = run("info", "s3://lidpm/s1.zarr", "--storage-options", opts)
    assert res.exit_code == 0, res.output
    assert "lidpm-store v2" in res.output and "4/4" in res.output
    res = run("build", "s3://lidpm/ds1", "s3://lidpm/s1.zarr", "-c", cfg)
    assert res.exit_code == 0 and "nothing to do" in res.output
    # a missing store and a bad URL: one line, exit 2
    res = run("info", "s3://lidpm/none.zarr", "--storage-options", opts)
    assert res.exit_code == 2 and "does not exist" in res.output
    res = run("info", "s3://lidpm/s1.zarr", "--storage-options", "{not json")
    assert res.exit_code == 2 and "--storage-options" in res.output
    # resample a store stage from S3 into a local tree
    res = run("resample", "s3://lidpm/s1.zarr", "--stage", "raw", "--sensor", "32beam", "--out", tmp_path / "r32",
              "--storage-options", opts)
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "r32/sequences/00/velodyne").glob("*.bin"))) == 4
    # train from the URL through a local cache
    cache = tmp_path / "cache"
    res = run("train", "s3://lidpm/s1.zarr", "--out", tmp_path / "run", "--max-steps", 2, "--n-points", 1000,
              "--n-cond", 100, "--threads", 1, "--cache", cache, "--storage-options", opts)
    assert res.exit_code == 0, res.output
    assert (tmp_path / "run/checkpoints/last.pt").is_file()
    cached = sorted(cache.rglob("*.npz"))
    assert 1 <= len(cached) <= 4
    from pipelines.train import store_samples

    samples = store_samples("s3://lidpm/s1.zarr", storage_options={"endpoint_url": endpoint}, cache=cache)
    for k in range(len(samples)):
        scan, gt = samples[k]
        ref_s = open_store(ref).read_samples(*samples.keys[k])
        np.testing.assert_array_equal(scan, ref_s["scan"])
        np.testing.assert_array_equal(gt, ref_s["gt"])
    fetched = samples.fetched
    assert fetched == 4 - len(cached)  # what the training run cached is not fetched again
    samples[0], samples[3]  # noqa: B018
    assert samples.fetched == fetched  # ... and neither is what this one cached
    assert not list((tmp_path / "run").rglob("*secret*"))
    for f in (tmp_path / "run").rglob("*"):
        if f.is_file() and f.suffix in (".yaml", ".json", ".txt"):
            assert SECRET not in f.read_text() and endpoint not in f.read_text()


@pytest.mark.slow
def test_a_drive_reads_the_same_from_s3_as_from_disk(s3, tmp_path):
    """The same synthetic world on disk and uploaded to S3 builds to equal stores, array by array, under the
    default settings: on S3 too the reader reads synth/config.json (the scans are instantaneous: never deskewed)
    and records what it decided."""
    from _readertools import synth_drive

    endpoint, fs = s3
    data = synth_drive(tmp_path / "data", n_scans=5, seed=3)
    fs.put(str(data) + "/", "lidpm/same/", recursive=True)
    opts = {"endpoint_url": endpoint}
    cfg = BuildConfig(**SMALL)
    build(data, tmp_path / "disk.zarr", config=cfg)
    build("s3://lidpm/same", "s3://lidpm/same.zarr", config=cfg, storage_options=opts)
    local = tmp_path / "s3copy.zarr"
    fs.get("lidpm/same.zarr/", str(local) + "/", recursive=True)
    assert_same_store(tmp_path / "disk.zarr", local, sources=False)
    disk, remote = open_store(tmp_path / "disk.zarr"), open_store(local)
    assert remote.map_record("00")["deskewed"] is False and disk.map_record("00")["deskewed"] is False
    d, r = disk.drive_info("00"), remote.drive_info("00")
    assert r["time_source"] == d["time_source"] == "instantaneous" and r["notes"] == d["notes"]


def _written_as(fmt: str, world, out):
    """The synthetic ``world`` written in the layout of reader ``fmt`` (the reader tests' fixture writers)."""
    if fmt == "nuscenes":
        from _fixture_nuscenes import write_nuscenes

        return write_nuscenes(out, world)
    if fmt == "kitti360":
        from _fixture_kitti360 import write_kitti360

        return write_kitti360(world, out)
    if fmt == "argoverse2":
        from _fixture_argoverse2 import write_log

        return write_log(world, out)
    if fmt == "waymo":
        from _fixture_waymo import write_waymo

        return write_waymo(world, out)
    if fmt == "rosbag":
        from _fixture_rosbag import write_bag

        out.mkdir(parents=True)
        return write_bag(world, out / "drive.bag")
    if fmt == "folder":  # the scans as a folder of KITTI .bin files: no labels, no poses
        import shutil

        shutil.copytree(world / "sequences" / "00" / "velodyne", out)
        return out
    from _fixture_posed_pcd import write_posed_pcd

    return write_posed_pcd(out, world)


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["nuscenes", "kitti360", "argoverse2", "waymo", "posed-pcd", "rosbag", "folder",
                                 "ouster"])
def test_every_reader_reads_the_same_from_s3_as_from_disk(s3, tmp_path, fmt, monkeypatch):
    """Each dataset layout, written from one synthetic world (Ouster: the real recording in ../shared/data),
    builds to equal stores (array by array, records but their source paths) from local disk and from the S3
    server: the readers read both through the same code (a bag, which rosbags reads from local files only, through
    its one fetched copy). Drives without poses (a bag, a folder) get the same KISS-ICP poses."""
    from _readertools import synth_drive

    endpoint, fs = s3
    monkeypatch.setenv("LIDPM_CACHE", str(tmp_path / "cache"))
    if fmt == "ouster":
        from conftest import SHARED_DATA

        folder = SHARED_DATA / "ouster"
        if not (folder / "OS-1-128_v2.3.0_1024x10.json").is_file():
            pytest.skip("the Ouster recordings are not present")
        root = tmp_path / "os1"
        root.mkdir()
        for name in ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json",
                     "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"):
            (root / name).write_bytes((folder / name).read_bytes())
    else:
        root = _written_as(fmt, synth_drive(tmp_path / "world", n_scans=3, seed=3), tmp_path / fmt)
    prefix = f"lidpm/readers-{fmt}/{root.name}"  # the same name (an Argoverse 2 log's is its id)
    if root.is_dir():
        fs.put(str(root) + "/", prefix + "/", recursive=True)
    else:
        fs.put(str(root), prefix)
    opts = {"endpoint_url": endpoint}
    cfg = BuildConfig(**SMALL)
    poses = "kiss-icp" if fmt in ("rosbag", "folder") else "file"
    build(root, tmp_path / "disk.zarr", config=cfg, fmt=fmt, poses=poses)
    build(f"s3://{prefix}", f"s3://{prefix}.zarr", config=cfg, storage_options=opts, fmt=fmt, poses=poses)
    local = tmp_path / "s3copy.zarr"
    fs.get(f"{prefix}.zarr/", str(local) + "/", recursive=True)
    if poses == "file":
        assert_same_store(tmp_path / "disk.zarr", local, sources=False)
    else:  # KISS-ICP's estimates differ in the last bits between runs (its threads): the scans read must not
        from _buildtools import store_arrays

        xa, xb = store_arrays(tmp_path / "disk.zarr"), store_arrays(local)
        raw = sorted(k for k in xa if "/raw/" in k)
        assert raw and raw == sorted(k for k in xb if "/raw/" in k)
        for k in raw:
            np.testing.assert_array_equal(xa[k], xb[k], err_msg=k)
        np.testing.assert_allclose(xa["sequences/00/poses"], xb["sequences/00/poses"], atol=1e-9)
    disk, remote = open_store(tmp_path / "disk.zarr"), open_store(local)
    d, r = disk.drive_info(disk.sequences[0]), remote.drive_info(remote.sequences[0])
    assert {k: v for k, v in d.items() if k != "notes"} == {k: v for k, v in r.items() if k != "notes"}


@pytest.mark.slow
def test_one_writer_per_store_on_s3_a_lease_that_expires_when_its_holder_dies(s3, tmp_path, monkeypatch):
    """No flock on object storage: the writer lock is a renewed lease, written with conditional PUTs where the
    endpoint honours them (moto does). A second writer is refused in one line naming the holder; a holder
    killed with kill -9 on this machine is seen dead (its pid is gone) and its lease taken over at once; one
    of another machine only when it is older than the TTL."""
    endpoint, fs = s3
    data = tiny_world(tmp_path / "data", n_scans=2, n_points=1000)
    opts = json.dumps({"endpoint_url": endpoint})
    monkeypatch.setenv("LIDPM_LOCK_TTL", "3")
    code = ("import sys, time\nfrom lidpm_data.store.lock import writer_lock\nfrom lidpm_data.storage import Location\n"
            f"with writer_lock(Location('s3://lidpm/locked.zarr', {{'endpoint_url': {endpoint!r}}}), 'holder-cmd'):\n"
            "    print('held', flush=True)\n    time.sleep(120)\n")
    holder = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "LIDPM_LOCK_TTL": "3"})
    try:
        assert holder.stdout.readline().strip() == "held"
        time.sleep(2)  # longer than a renewal period: the lease is renewed, not just fresh
        res = run("build", data, "s3://lidpm/locked.zarr", "--storage-options", opts, "-c", _small_cfg(tmp_path))
        assert res.exit_code == 2, res.output
        line = [ln for ln in res.output.splitlines() if ln.strip()][-1]
        assert "another writer" in line and f"pid {holder.pid}" in line and "holder-cmd" in line
        assert not fs.exists("lidpm/locked.zarr/zarr.json")  # the refused build wrote nothing
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    res = run("build", data, "s3://lidpm/locked.zarr", "--storage-options", opts, "-c", _small_cfg(tmp_path))
    assert res.exit_code == 0, res.output  # the holder's pid is gone: no wait for its lease to run out
    node = "lidpm/locked.zarr/.lidpm-writer.lock/zarr.json"
    for age, code in ((0.5, 2), (3.5, 0)):  # a holder on another machine: its lease lasts the TTL (3 s here)
        lease = {"pid": 1, "host": "elsewhere", "command": "far", "since": time.time() - age,
                 "renewed": time.time() - age, "token": "f" * 16}
        fs.pipe_file(node, json.dumps({"zarr_format": 3, "node_type": "group",
                                       "attributes": {"writer": lease, "lock": "conditional-put"}}).encode())
        res = run("build", data, "s3://lidpm/locked.zarr", "--storage-options", opts, "-c", _small_cfg(tmp_path))
        assert res.exit_code == code, res.output
        assert code == 0 or "pid 1 on elsewhere (far)" in res.output
    lease = json.loads(fs.cat_file("lidpm/locked.zarr/.lidpm-writer.lock/zarr.json"))
    assert lease["attributes"]["writer"] == {}  # released: no stale holder
    assert lease["attributes"]["lock"] == "conditional-put"
    res = run("info", "s3://lidpm/locked.zarr", "--storage-options", opts, "--no-config")
    assert res.exit_code == 0 and "writer lock: conditional put" in res.output, res.output
    _no_secrets(fs, "lidpm/locked.zarr", endpoint)


@pytest.mark.slow
def test_conditional_put_lock_lets_exactly_one_of_two_racing_writers_in(s3):
    """10 pairs of writers started together on the local S3 server: in each pair exactly one takes the lock
    and the other is refused in one line. Five race for a store without a lock object (If-None-Match: *),
    five for one a writer has released (If-Match on the ETag both read)."""
    from lidpm_data.storage import Location
    from lidpm_data.store.lock import lock_state, writer_lock

    endpoint, fs = s3
    opts = {"endpoint_url": endpoint}
    urls = [f"s3://lidpm/race{k}.zarr" for k in range(10)]
    for url in urls[5:]:
        with writer_lock(Location(url, opts), "earlier writer"):
            pass
    results = race_writers(endpoint, urls[:5]) + race_writers(endpoint, urls[5:])
    for url, pair in zip(urls, results, strict=True):
        assert sorted(t.split()[0] for t in pair if t) == ["got", "refused"], (url, pair)
        got, refused = sorted(pair)
        assert got.split()[1] == "conditional-put"
        assert "another writer is working on it" in refused and "(racer)" in refused
        assert len(refused.splitlines()) == 1  # one line, no traceback
        assert abs(float(got.split()[2]) - float(refused.split()[1])) < 1.0, pair  # they did start together
        assert lock_state(Location(url, opts)) == {"kind": "conditional-put", "writer": {}}


@pytest.mark.slow
def test_lock_falls_back_to_the_lease_where_the_endpoint_ignores_conditions(s3, tmp_path):
    """Behind a proxy that drops If-Match / If-None-Match (an S3-compatible server that ignores them), the
    probe PUT is not refused: the lock is the unconditional lease with its read-back guard, and says so."""
    from _s3tools import s3_proxy

    from lidpm_data.storage import Location
    from lidpm_data.store.lock import StoreLocked, lock_state, writer_lock

    endpoint, fs = s3
    data = tiny_world(tmp_path / "data", n_scans=2, n_points=1000)
    with s3_proxy(endpoint, strip=("if-match", "if-none-match")) as (proxy, _):
        url = "s3://lidpm/plain.zarr"
        code = ("import time\nfrom lidpm_data.store.lock import writer_lock\nfrom lidpm_data.storage import Location\n"
                f"with writer_lock(Location({url!r}, {{'endpoint_url': {proxy!r}}}), 'lease-holder') as lk:\n"
                "    print(lk.kind, flush=True)\n    time.sleep(120)\n")
        holder = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            assert holder.stdout.readline().strip() == "lease"
            with pytest.raises(StoreLocked) as info:
                with writer_lock(Location(url, {"endpoint_url": proxy}), "second"):
                    pass
            assert f"pid {holder.pid}" in str(info.value) and "lease-holder" in str(info.value)
        finally:
            holder.send_signal(signal.SIGTERM)
            holder.wait()
        opts = json.dumps({"endpoint_url": proxy})
        res = run("build", data, "s3://lidpm/plain2.zarr", "--storage-options", opts, "-c", _small_cfg(tmp_path))
        assert res.exit_code == 0, res.output
        res = run("info", "s3://lidpm/plain2.zarr", "--storage-options", opts, "--no-config")
        assert res.exit_code == 0 and "writer lock: lease" in res.output, res.output
    assert lock_state(Location("s3://lidpm/plain2.zarr", {"endpoint_url": endpoint}))["kind"] == "lease"


def _small_cfg(tmp_path):
    cfg = tmp_path / "small.yaml"
    cfg.write_text(yaml.safe_dump(SMALL))
    return cfg


@pytest.mark.slow
def test_cluster_without_shared_disk_builds_and_completes_on_s3(s3, tmp_path):
    """The README's cluster recipe: a dask scheduler and two workers (separate working directories, the
    endpoint and credentials from their environment), ``build`` and ``complete`` with the dataset and the
    store on S3. One worker is killed mid-build; the store still equals a local synchronous build."""
    endpoint, fs = s3
    data = tiny_world(tmp_path / "data", n_scans=16, n_points=3000)
    fs.put(str(data) + "/", "lidpm/ds2/", recursive=True)
    ref = tmp_path / "ref.zarr"
    build(data, ref, config=BuildConfig(**SMALL))
    cfg = tmp_path / "build.yaml"
    cfg.write_text(yaml.safe_dump(SMALL))
    env = {**os.environ, **s3_env(endpoint), "PYTHONPATH": str(ROOT), "LIDPM_RECORD_FLUSH_SECONDS": "0",
           "COLUMNS": "200", "OMP_NUM_THREADS": "1"}
    with dask_cluster(tmp_path / "cluster", 2, s3_env(endpoint)) as (address, workers):
        cmd = [sys.executable, "-m", "pipelines", "build", "s3://lidpm/ds2", "s3://lidpm/s2.zarr", "--scheduler",
               address, "-c", str(cfg)]
        log = open(tmp_path / "build.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT)
        killed = False
        t0 = time.monotonic()
        try:
            while proc.poll() is None and time.monotonic() - t0 < 240:
                try:
                    recs = json.loads(fs.cat_file("lidpm/s2.zarr/sequences/00/records/crop/zarr.json")
                                      )["attributes"]["scans"]
                except (FileNotFoundError, ValueError, KeyError):
                    recs = {}
                if len(recs) >= 2 and not killed:
                    os.kill(workers[1].pid, signal.SIGKILL)  # mid crop + sample
                    killed = True
                fs.invalidate_cache()
                time.sleep(0.05)
            proc.wait(timeout=max(1.0, 300 - (time.monotonic() - t0)))
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            log.close()
        output = (tmp_path / "build.log").read_text()
        assert proc.returncode == 0, output
        assert killed and workers[1].poll() is not None
        assert SECRET not in output and KEY not in output
        local = tmp_path / "copy.zarr"
        fs.get("lidpm/s2.zarr/", str(local) + "/", recursive=True)
        assert_same_store(ref, local, sources=False)
        # complete a scan on the remaining worker, the store on S3 (5 DPM-Solver steps: a test, not a result)
        res = subprocess.run([sys.executable, "-m", "pipelines", "complete", "s3://lidpm/s2.zarr", "--run", "c",
                              "--scans", "3", "--steps", "5", "--scheduler", address], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=540)
        assert res.returncode == 0, res.stdout + res.stderr
    st = open_store("s3://lidpm/s2.zarr", storage_options={"endpoint_url": endpoint})
    assert st.run_keys("c") == [("00", 3)]
    assert st.run_config("c")["input"] == "s3://lidpm/s2.zarr"
    _no_secrets(fs, "lidpm/s2.zarr", endpoint)
    # the same completion of a local copy, synchronously: identical clouds
    from pipelines.complete import CompleteConfig, default_checkpoint, resolve_refine, run_completion

    run_completion(local, CompleteConfig(checkpoint=default_checkpoint(), steps=5, refine=resolve_refine(None, None)),
                   run_name="c", scans={3}, scheduler="synchronous")  # the command's defaults: bundled refinement
    np.testing.assert_array_equal(open_store(local).read_run("c", "00", 3), st.read_run("c", "00", 3))
    res = run("evaluate", "s3://lidpm/s2.zarr", "--run", "c", "--json", "--out", tmp_path / "ev",
              "--storage-options", json.dumps({"endpoint_url": endpoint}))
    assert res.exit_code == 0, res.output
    scores = json.loads(res.output.strip().splitlines()[-1])  # {method: metrics}
    assert next(iter(scores.values()))["cd"] > 0
    assert (tmp_path / "ev/report.md").is_file()


@pytest.mark.slow
def test_ddp_training_from_s3_under_torchrun(s3, tmp_path):
    """``torchrun --nproc_per_node 2`` (gloo, CPU) trains from the store's URL; both ranks share the cache."""
    import torch
    from _s3tools import free_port

    endpoint, fs = s3
    data = tiny_world(tmp_path / "data", n_scans=4, n_points=1500)
    opts = {"endpoint_url": endpoint}
    build(data, "s3://lidpm/s3.zarr", config=BuildConfig(**SMALL), storage_options=opts)
    out, cache = tmp_path / "ddp", tmp_path / "cache"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(free_port()), "-m", "pipelines", "train", "s3://lidpm/s3.zarr", "--out", str(out),
           "--max-steps", "2", "--n-points", "1000", "--n-cond", "100", "--threads", "1", "--cache", str(cache),
           "--storage-options", json.dumps(opts)]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    ck = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert ck["world_size"] == 2 and ck["step"] == 2
    assert 1 <= len(list(cache.rglob("*.npz"))) <= 4
    assert SECRET not in res.stdout + res.stderr and endpoint not in res.stdout + res.stderr
