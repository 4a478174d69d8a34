"""Completion with refinement: both clouds stored, identity refinement, stages in evaluate, CLI options."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from _buildtools import copy_store
from typer.testing import CliRunner

from lidpm_data.errors import DataError
from pipelines.cli import app
from pipelines.complete import CompleteConfig, resolve_refine, run_completion

N_COND = 150

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def small_store(tmp_path_factory, completion_store) -> Path:
    """This module's copy of the session's completion store (its tests write runs into it)."""
    return copy_store(completion_store, tmp_path_factory.mktemp("refcomplete"))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory, completion_store, tiny_diffusion) -> dict[str, str]:
    """The session's 1-step diffusion model, a 1-step refinement model (trained on the same two samples) and the
    latter with zeroed offsets (identity)."""
    from lidpm_data.store import open_store
    from lidpm_model.checkpoint import save_checkpoint
    from lidpm_model.refine_training import RefineTrainConfig, train_refine

    st = open_store(completion_store)
    samples = [(st.read_samples(*k)["scan"], st.read_samples(*k)["gt"]) for k in st.scan_keys()[:2]]
    d = tmp_path_factory.mktemp("runs")
    ref = train_refine(RefineTrainConfig(max_steps=1, n_points=N_COND * 10), samples, d / "ref")
    raw = torch.load(ref.checkpoint, weights_only=True)
    raw["model"]["model_refine.last.2.weight"].zero_()
    raw["model"]["model_refine.last.2.bias"].zero_()
    save_checkpoint(d / "identity.pt", raw)
    return {"diffusion": tiny_diffusion, "refine": str(ref.checkpoint), "identity": str(d / "identity.pt")}


@pytest.mark.slow
def test_refined_run_keeps_both_clouds_and_identity_refinement(small_store, checkpoints, tmp_path):
    from lidpm_data.store import open_store

    cfg = CompleteConfig(checkpoint=checkpoints["diffusion"], seed=1, steps=3)
    plain = run_completion(small_store, cfg, run_name="plain", scans={0, 1})
    ident = run_completion(small_store, cfg.model_copy(update={"refine": checkpoints["identity"]}),
                           run_name="ident", scans={0, 1})
    refd = run_completion(small_store, cfg.model_copy(update={"refine": checkpoints["refine"]}),
                          run_name="ref", scans={0, 1})
    st = open_store(small_store)
    for k in st.run_keys("plain"):
        diffusion = st.read_run("plain", *k)
        # the diffusion output is the same with or without refinement, and stored beside the refined cloud
        np.testing.assert_array_equal(st.read_run("ident", *k, stage="diffusion"), diffusion)
        np.testing.assert_array_equal(st.read_run("ref", *k, stage="diffusion"), diffusion)
        # zero offsets: every point 6 times (the post-processing keeps them all)
        np.testing.assert_array_equal(st.read_run("ident", *k), np.repeat(diffusion, 6, axis=0))
        refined = st.read_run("ref", *k, stage="refined")
        np.testing.assert_array_equal(refined, st.read_run("ref", *k))
        assert 0 < len(refined) <= 6 * len(diffusion) and not np.array_equal(refined, np.repeat(diffusion, 6, 0))
        attrs = st.run_attrs("ref", *k)
        assert attrs["stage"] == "refined" and attrs["diffusion_points"] == len(diffusion)
        np.testing.assert_array_equal(st.read_run("plain", *k, stage="diffusion"), diffusion)
        with pytest.raises(DataError, match="without refinement"):
            st.read_run("plain", *k, stage="refined")
    assert st.run_config("ref")["refine"] == checkpoints["refine"] and st.run_config("plain")["refine"] is None
    assert all(c.diffusion_points is not None for c in refd.completions)
    assert all(c.diffusion_points is None for c in plain.completions)
    assert {c.key for c in ident.completions} == {("00", 0), ("00", 1)}


def _cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.slow
def test_cli_refine_options_evaluate_stages_and_files(small_store, checkpoints, tmp_path):
    base = ["complete", small_store, "--checkpoint", checkpoints["diffusion"], "--scans", "0", "--steps", "2"]
    res = _cli(*base, "--run", "cli_ref", "--refine", checkpoints["refine"])
    assert res.exit_code == 0, res.output
    assert "refined 6x" in res.output and "stage 'diffusion'" in res.output
    res = _cli(*base, "--run", "cli_bad", "--refine", checkpoints["diffusion"])  # a diffusion checkpoint
    assert res.exit_code == 2 and "not a refinement one" in res.output
    res = _cli(*base, "--run", "cli_bad", "--refine", tmp_path / "missing.pt")
    assert res.exit_code == 2 and "missing.pt" in res.output
    scores = {}
    for stage in ("diffusion", "refined"):
        res = _cli("evaluate", small_store, "--run", "cli_ref", "--stage", stage, "--json", "--images", 0,
                   "--out", tmp_path / f"ev_{stage}")
        assert res.exit_code == 0, res.output
        scores[stage] = res.output
    assert scores["diffusion"] != scores["refined"]
    res = _cli("evaluate", small_store, "--run", "cli_ref", "--stage", "raw")
    assert res.exit_code == 2
    # file inputs: ply/ holds the refined cloud, diffusion/ the diffusion output
    from lidpm_data.formats.pointio import read_cloud
    from lidpm_data.store import open_store

    st = open_store(small_store)
    np.save(tmp_path / "scan.npy", st.read_raw("00", 0)[0][:, :3])
    out = tmp_path / "files"
    res = _cli("complete", tmp_path / "scan.npy", "--out", out, "--checkpoint", checkpoints["diffusion"],
               "--steps", "2", "--refine", checkpoints["identity"])
    assert res.exit_code == 0, res.output
    diffusion = read_cloud(out / "diffusion" / "scan.ply").xyz
    np.testing.assert_allclose(read_cloud(out / "ply" / "scan.ply").xyz, np.repeat(diffusion, 6, axis=0))


def test_resolve_refine_defaults(checkpoints, tmp_path):
    assert resolve_refine("none", None) is None
    assert resolve_refine(None, checkpoints["diffusion"]) is None  # a user's diffusion model: no refinement
    assert resolve_refine(checkpoints["refine"], checkpoints["diffusion"]) == checkpoints["refine"]
    with pytest.raises(DataError, match="no such checkpoint"):
        resolve_refine(str(tmp_path / "nope.pt"), None)


@pytest.mark.slow
def test_bench_finetune_refines_a_stored_run_again_as_complete_does(small_store, checkpoints):
    """bench_finetune --diffusion-from: a stored run's diffusion outputs refined again with the run's own refiner
    give its refined clouds exactly; with the identity refiner, each diffusion point six times."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_finetune as bf

    from lidpm_data.store import open_store

    cfg = CompleteConfig(checkpoint=checkpoints["diffusion"], seed=2, steps=2, refine=checkpoints["refine"])
    run_completion(small_store, cfg, run_name="source", scans={0, 2})
    assert bf.refine_stored(small_store, "source", "again", checkpoints["refine"], [0, 2]) > 0
    bf.refine_stored(small_store, "source", "ident2", checkpoints["identity"], [2])
    st = open_store(small_store)
    assert st.run_keys("again") == st.run_keys("source") and st.run_keys("ident2") == [("00", 2)]
    for k in st.run_keys("source"):
        np.testing.assert_array_equal(st.read_run("again", *k), st.read_run("source", *k))
        np.testing.assert_array_equal(st.read_run("again", *k, stage="diffusion"),
                                      st.read_run("source", *k, stage="diffusion"))
    np.testing.assert_array_equal(st.read_run("ident2", "00", 2),
                                  np.repeat(st.read_run("source", "00", 2, stage="diffusion"), 6, axis=0))
    assert st.run_config("again")["diffusion_from"] == "source"
    # --fused: the raw scan scored as evaluate's scan baseline scores it; the fused scene holds the whole scan
    from pipelines.report import evaluate_store

    fused = bf.fused_rows(small_store, ("source", "again"), [0, 2])
    base = evaluate_store(small_store, "source", ["scan"], max_images=0).summary()["scan"]
    for k in ("cd", "iou_0.2", "fscore"):
        assert fused["scan"][k] == pytest.approx(float(base[k]), abs=1e-4)
    assert set(fused["per_scan"]) == {"0", "2"} and 0 <= fused["kept_share"] <= 1
    assert fused["fused"]["recall"] >= fused["scan"]["recall"] - 1e-6
    assert st.run_config("ident2")["refine"] == checkpoints["identity"]
    with pytest.raises(SystemExit, match="lacks scans"):
        bf.refine_stored(small_store, "source", "x", checkpoints["refine"], [0, 1])
    run_completion(small_store, cfg.model_copy(update={"refine": None}), run_name="unrefined", scans={0})
    with pytest.raises(SystemExit, match="was not refined"):
        bf.refine_stored(small_store, "unrefined", "x", checkpoints["refine"], [0])
