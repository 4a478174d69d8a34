"""Official LiDPM / LiDiff checkpoints: safe reading, import, and the upstream outputs of the fixtures.

The fixtures (``../shared/data/upstream_checkpoints``, read SOURCE.md there) are small (cr 0.25) checkpoints in
the releases' Lightning layout with inputs and outputs of the upstream networks run on MinkowskiEngine; tests
that use them skip when ``../shared`` is absent. Malicious and damaged files are built here in ``tmp_path``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lidpm_model.errors import CheckpointError
from lidpm_model.upstream import import_checkpoint, pickle_globals, read_lightning, sha256_file
from pipelines.cli import app

UPSTREAM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "upstream_checkpoints"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def upstream() -> Path:
    if not (UPSTREAM / "SOURCE.md").is_file():
        pytest.skip("../shared/data/upstream_checkpoints is not present")
    return UPSTREAM


def _fixture(upstream: Path, name: str) -> tuple[dict, dict]:
    meta = json.loads((upstream / f"{name}_io.json").read_text())
    with np.load(upstream / f"{name}_io.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return meta, arrays


def _close_to_upstream(got: np.ndarray, arrays: dict, meta: dict, name: str, key: str) -> None:
    """Within twice upstream's own float32 error of the float64 reference, and within three times it of
    upstream's float32 output (the fixture JSON's max_abs_diff_f32_vs_f64)."""
    tol = meta["max_abs_diff_f32_vs_f64"][key]
    err64 = float(np.abs(got - arrays[f"{name}_f64"]).max())
    err32 = float(np.abs(got - arrays[f"{name}_f32"]).max())
    assert err64 <= 2 * tol and err32 <= 3 * tol, (name, err64, err32, tol)


# ----------------------------------------------------------------------------- the three fixtures
@pytest.mark.slow
@pytest.mark.parametrize("name, kind, norm", [("lidpm", "lidpm", "instance"), ("lidiff", "lidiff", "batch")])
def test_diffusion_fixture_imports_and_reproduces_upstream(upstream, tmp_path, name, kind, norm):
    from lidpm_model.checkpoint import load_checkpoint, net_from_checkpoint

    src = upstream / f"{name}_cr025.ckpt"
    meta, z = _fixture(upstream, name)
    out = tmp_path / f"{name}.pt"
    res = run("import-checkpoint", src, out)
    assert res.exit_code == 0, res.output
    assert f"kind: {kind} (channel ratio 0.25, {norm} norm)" in res.output
    assert f"parameters: {meta['checkpoint_facts']['parameters']:,}" in res.output
    ck = torch.load(out, map_location="cpu", weights_only=True)  # plain types only
    prov = ck["provenance"]
    assert prov["source"] == src.name and prov["sha256"] == sha256_file(src) and prov["kind"] == kind
    assert prov["hyper_parameters"]["model"]["cr"] == 0.25 and prov["hyper_parameters"]["diff"]["t_steps"] == 1000
    assert len(ck["model"]) == meta["checkpoint_facts"]["state_dict_keys"]
    assert ck["config"]["formulation"] == kind and ck["net_config"]["norm"] == norm

    net = net_from_checkpoint(load_checkpoint(out), out).eval()
    t = torch.from_numpy(z["t"])
    with torch.no_grad():
        cond = net.partial_enc(torch.from_numpy(z["cond"])[None])
        ordered = cond.with_row_order(torch.from_numpy(z["cond_enc_coords"]))  # MinkowskiEngine's row order
        eps_c, eps_u = net.predict_eps_pair(torch.from_numpy(z["x_t"])[None], t, ordered)
    eps_c, eps_u = eps_c[0].numpy(), eps_u[0].numpy()
    _close_to_upstream(eps_c, z, meta, "out_cond", "cond")
    _close_to_upstream(eps_u, z, meta, "out_uncond", "uncond")
    _close_to_upstream(eps_u + 6.0 * (eps_c - eps_u), z, meta, "out_guided", "guided")


def test_refine_fixture_imports_and_reproduces_upstream(upstream, tmp_path):
    from lidpm_model.refine_training import load_refine_net

    src = upstream / "refine_cr025.ckpt"
    meta, z = _fixture(upstream, "refine")
    out = tmp_path / "refine.pt"
    res = run("import-checkpoint", src, out, "--kind", "lidiff-refine")
    assert res.exit_code == 0, res.output
    assert "kind: lidiff-refine (channel ratio 0.25, batch norm)" in res.output and "6 offsets per point" in res.output
    ck = torch.load(out, map_location="cpu", weights_only=True)
    assert ck["task"] == "refine" and ck["provenance"]["sha256"] == sha256_file(src)
    assert len(ck["model"]) == meta["checkpoint_facts"]["state_dict_keys"]
    net = load_refine_net(out)
    pts = torch.from_numpy(z["points"])[None]
    with torch.no_grad():
        offsets = net.offsets(pts)[0].reshape(-1, 18).numpy()
        upsampled = net(pts)[0].numpy()
    _close_to_upstream(offsets, z, meta, "offsets", "offsets")
    _close_to_upstream(upsampled, z, meta, "upsampled", "upsampled")
    from lidpm_model.checkpoint import load_checkpoint

    with pytest.raises(CheckpointError, match="refinement checkpoint, not a diffusion one"):
        load_checkpoint(src)  # complete --checkpoint refine_net.ckpt


def test_upstream_file_loads_directly_as_a_checkpoint(upstream):
    from lidpm_model.checkpoint import load_checkpoint, net_from_checkpoint

    src = upstream / "lidpm_cr025.ckpt"
    ck = load_checkpoint(src)  # converted in memory, the same checks
    net = net_from_checkpoint(ck, src)
    assert net.config.norm == "instance" and net.config.cr == 0.25
    assert ck["provenance"]["sha256"] == sha256_file(src)


def test_plain_dict_hyper_parameters_are_accepted(upstream, tmp_path):
    ckpt = read_lightning(upstream / "lidiff_cr025.ckpt")
    ckpt["hyper_parameters"] = json.loads(json.dumps(ckpt["hyper_parameters"]))  # a plain dict
    plain = tmp_path / "plain.ckpt"
    torch.save(ckpt, plain)
    assert not any("AttributeDict" in g for g in pickle_globals(_data_pkl(plain)))
    imported = import_checkpoint(plain)
    assert imported.kind == "lidiff" and imported.payload["provenance"]["hyper_parameters"]["diff"]["s_steps"] == 50


def test_bad_upstream_files_give_one_line_and_exit_2(upstream, tmp_path):
    src = upstream / "lidiff_cr025.ckpt"
    res = run("import-checkpoint", src, tmp_path / "a.pt", "--kind", "lidpm")
    assert res.exit_code == 2 and "this is a lidiff checkpoint, not lidpm" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "a.pt").exists()

    cut = tmp_path / "cut.ckpt"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    res = run("import-checkpoint", cut, tmp_path / "b.pt")
    assert res.exit_code == 2 and "cut.ckpt" in res.output and "truncated" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "b.pt").exists()

    ckpt = read_lightning(src)
    del ckpt["state_dict"]["model.last.2.bias"]
    holed = tmp_path / "holed.ckpt"
    torch.save(ckpt, holed)
    res = run("import-checkpoint", holed, tmp_path / "c.pt")
    assert res.exit_code == 2 and "1 missing (model.last.2.bias)" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "c.pt").exists()
    for text in (res.output,):
        assert "weights_only=False" not in text


# ----------------------------------------------------------------------------- safety (no fixture needed)
def _data_pkl(path: Path) -> bytes:
    import zipfile

    with zipfile.ZipFile(path) as zf:
        return zf.read(next(n for n in zf.namelist() if n.endswith("data.pkl")))


class _Payload:
    """Pickles as a call of ``os.system`` (what a malicious checkpoint does)."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


@pytest.mark.parametrize("protocol", [2, 4])  # 4: STACK_GLOBAL takes the names from the stack
def test_a_pickle_naming_another_global_is_refused_without_running_it(tmp_path, protocol):
    marker = tmp_path / "ran"
    evil = tmp_path / "evil.ckpt"
    torch.save({"pytorch-lightning_version": "1.5.10", "epoch": 0,
                "state_dict": {"model_refine.stem.0.kernel": torch.zeros(27, 3, 8)},
                "hyper_parameters": {"x": _Payload(f"touch {marker}")}}, evil, pickle_protocol=protocol)
    assert f"{os.system.__module__}.system" in pickle_globals(_data_pkl(evil))
    with pytest.raises(CheckpointError, match=r"refused: .*\.system, which a LiDPM/LiDiff checkpoint never holds"):
        read_lightning(evil)
    res = run("import-checkpoint", evil, tmp_path / "out.pt")
    assert res.exit_code == 2 and "refused" in res.output and len(res.output.strip().splitlines()) == 1
    assert "weights_only=False" not in res.output
    from lidpm_model.checkpoint import load_checkpoint

    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(evil)  # complete --checkpoint takes the same path
    assert not marker.exists() and not (tmp_path / "out.pt").exists()


def test_a_lightning_file_of_unknown_networks_is_refused(tmp_path):
    other = tmp_path / "other.ckpt"
    torch.save({"pytorch-lightning_version": "1.7.7", "state_dict": {"backbone.conv1.weight": torch.zeros(3)},
                "hyper_parameters": {}}, other)
    res = run("import-checkpoint", other, tmp_path / "o.pt")
    assert res.exit_code == 2 and "not a LiDPM or LiDiff checkpoint" in res.output


# ----------------------------------------------------------------------------- completion with upstream files
@pytest.mark.slow
@pytest.mark.parametrize("name", ["lidpm", "lidiff"])
def test_complete_runs_on_upstream_checkpoints(upstream, tmp_path, name):
    """The whole path runs on the .ckpt files themselves (random weights: the output is noise): LiDPM's, and
    LiDiff's diffusion network with its refinement network. One solver step keeps the random network's output
    from diverging; 300 condition points keep it fast."""
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_model.toy import toy_scene

    scan, _ = toy_scene(20000, seed=0)  # 2,000 scan points: above complete's 1,000-point minimum
    np.save(tmp_path / "scan.npy", scan * 12.0)  # 10-25 m from the sensor
    out = tmp_path / "out"
    refine = ["--refine", upstream / "refine_cr025.ckpt"] if name == "lidiff" else []
    res = run("complete", tmp_path / "scan.npy", "--out", out, "--checkpoint", upstream / f"{name}_cr025.ckpt",
              "--cond-points", 300, "--steps", 1, *refine)
    assert res.exit_code == 0, res.output
    assert (out / "ply" / "scan.ply").is_file() and (out / "velodyne" / "scan.bin").is_file()
    config = json.loads((out / "complete.json").read_text())
    assert config["n_cond"] == 300 and config["steps"] == 1
    assert config["disc_points"] == (0 if name == "lidiff" else 1000)  # LiDiff's start cloud has no ground disc
    if name == "lidiff":
        assert "refined 6x" in res.output
        diffused = read_cloud(out / "diffusion" / "scan.ply").xyz
        refined = read_cloud(out / "ply" / "scan.ply").xyz
        assert 0 < len(refined) <= 6 * len(diffused)
