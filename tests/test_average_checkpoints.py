"""scripts/average_checkpoints.py: the weight average of two checkpoints of one network, the mean of several."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lidpm_model.checkpoint import load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "average_checkpoints.py"
BUNDLED = ROOT / "lidpm_model" / "resources" / "tiny_synthetic.pt"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True, cwd=ROOT)


def test_weights_are_interpolated_and_the_result_loads(tmp_path):
    a = load_checkpoint(BUNDLED)
    b = {**a, "model": {k: v + 1.0 if v.is_floating_point() else v for k, v in a["model"].items()}, "step": 77}
    save_checkpoint(tmp_path / "b.pt", b)
    res = run(BUNDLED, tmp_path / "b.pt", "--weight", "0.25", "-o", tmp_path / "avg.pt", "--note", "a test")
    assert res.returncode == 0, res.stderr
    out = load_checkpoint(tmp_path / "avg.pt")
    assert out["step"] == 77 and "0.75 x A + 0.25 x B; a test" == out["provenance"]
    for name, wa in a["model"].items():
        expect = wa + 0.25 if wa.is_floating_point() else wa
        assert torch.allclose(out["model"][name], expect, atol=1e-6), name
    assert "optimizer" not in out


@pytest.mark.parametrize("weight", ["-0.1", "1.5"])
def test_a_weight_outside_zero_one_is_refused(tmp_path, weight):
    res = run(BUNDLED, BUNDLED, "--weight", weight, "-o", tmp_path / "x.pt")
    assert res.returncode != 0 and "must lie in [0, 1]" in res.stderr and not (tmp_path / "x.pt").exists()


def test_checkpoints_of_different_networks_are_refused(tmp_path):
    refine = ROOT / "lidpm_model" / "resources" / "refine_tiny_synthetic.pt"
    res = run(BUNDLED, refine, "--weight", "0.5", "-o", tmp_path / "x.pt")
    assert res.returncode != 0 and "not the same task and network" in res.stderr
    assert not (tmp_path / "x.pt").exists()


def test_the_mean_of_several_checkpoints(tmp_path):
    a = load_checkpoint(BUNDLED)
    paths = []
    for k, step in enumerate((100, 200, 300)):
        shifted = {n: v + float(k) if v.is_floating_point() else v for n, v in a["model"].items()}
        save_checkpoint(tmp_path / f"s{step}.pt", {**a, "model": shifted, "step": step})
        paths.append(tmp_path / f"s{step}.pt")
    res = run(*paths, "--mean", "-o", tmp_path / "swa.pt")
    assert res.returncode == 0, res.stderr
    out = load_checkpoint(tmp_path / "swa.pt")
    assert out["step"] == 300 and out["provenance"] == "mean of 3 checkpoints (steps 100, 200, 300)"
    for name, wa in a["model"].items():  # (w + 0 + w + 1 + w + 2) / 3
        assert torch.allclose(out["model"][name], wa + 1.0 if wa.is_floating_point() else wa, atol=1e-5), name


def test_weight_and_mean_are_one_or_the_other(tmp_path):
    for args in ((BUNDLED, BUNDLED), (BUNDLED, BUNDLED, "--mean", "--weight", "0.5"),
                 (BUNDLED, BUNDLED, BUNDLED, "--weight", "0.5"), (BUNDLED, "--mean")):
        res = run(*args, "-o", tmp_path / "x.pt")
        assert res.returncode != 0 and "--weight" in res.stderr and not (tmp_path / "x.pt").exists(), args


def test_bad_input_exits_2_with_one_line(tmp_path):
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    res = run(BUNDLED, tmp_path / "bad.pt", "--weight", "0.5", "-o", tmp_path / "x.pt")
    assert res.returncode == 2 and "bad.pt" in res.stderr.splitlines()[-1] and not (tmp_path / "x.pt").exists()
    assert "--mean" in run("--help").stdout  # the help shows the examples
