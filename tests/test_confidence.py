"""The confidence rule of completed points (surface support, agreement of samples drawn with other seeds) and
their labels from a labelled map; both wired into the fused scene and the sequence scene."""

from __future__ import annotations

import numpy as np
import pytest

from lidpm_data.drive.confidence import (
    ConfidenceConfig,
    LabelConfig,
    agreement_count,
    confident_mask,
    vote_labels,
)


def _plane(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Observed points on the ground z = -1.7 in 5 < x < 15, |y| < 5."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(5, 15, n), rng.uniform(-5, 5, n), np.full(n, -1.7)])


def test_a_point_near_the_observed_surface_is_confident_up_to_the_radius():
    obs = np.array([[10.0, 0.0, -1.7]])
    cfg = ConfidenceConfig(surface_radius=0.14, samples=1)
    pts = obs + np.array([[0.0, 0.0, 0.10], [0.0, 0.0, 0.139], [0.0, 0.0, 0.141], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(confident_mask(pts, obs, (), cfg), [True, True, False, False])
    wider = cfg.model_copy(update={"surface_radius": 0.2})
    np.testing.assert_array_equal(confident_mask(pts, obs, (), wider), [True, True, True, False])


def test_far_points_are_confident_only_where_another_sample_agrees():
    obs = _plane()
    far = np.array([[30.0, 0.0, 0.0], [30.0, 5.0, 0.0], [30.0, 10.0, 0.0], [-20.0, 0.0, 1.0]])
    other_a = far[:3] + np.array([[0.02, 0, 0], [0.05, 0, 0], [0.0, 0.01, 0]])  # agrees with 0 and 2 at 0.03 m
    other_b = far[:2] + np.array([[0.0, 0.0, 0.01], [0.0, 0.0, 0.025]])  # agrees with 0 and 1
    cfg = ConfidenceConfig(agree_radius=0.03)
    np.testing.assert_array_equal(agreement_count(far, [other_a, other_b], 0.03), [2, 1, 1, 0])
    np.testing.assert_array_equal(confident_mask(far, obs, [other_a], cfg), [True, False, True, False])
    np.testing.assert_array_equal(confident_mask(far, obs, [other_a, other_b], cfg), [True, True, True, False])
    two = cfg.model_copy(update={"min_agree": 2})
    np.testing.assert_array_equal(confident_mask(far, obs, [other_a, other_b], two), [True, False, False, False])
    assert not confident_mask(far, obs, (), cfg).any()  # one sample: no agreement to test
    assert confident_mask(far, obs, (), ConfidenceConfig(keep="all")).all()


def test_confidence_config_refuses_bad_settings():
    with pytest.raises(ValueError):
        ConfidenceConfig(keep="some")
    with pytest.raises(ValueError):
        ConfidenceConfig(samples=0)
    with pytest.raises(ValueError):
        LabelConfig(min_agreement=0)


def _labelled_map():
    """A road (label 40) at z = -1.7 for x < 10, a wall (label 50) at x = 10, and a patch at 20 < x < 22 whose
    labels alternate (40/50, a checkerboard: the map itself is unsure there)."""
    g = np.mgrid[0:10:0.1, -3:3:0.1].reshape(2, -1).T
    road = np.column_stack([g, np.full(len(g), -1.7)])
    h = np.mgrid[-3:3:0.1, -1.7:1.0:0.1].reshape(2, -1).T
    wall = np.column_stack([np.full(len(h), 10.0), h])
    q = np.mgrid[20:22:0.1, 0:2:0.1].reshape(2, -1).T
    patch = np.column_stack([q, np.full(len(q), -1.7)])
    checker = np.where((np.round(q[:, 0] * 10) + np.round(q[:, 1] * 10)) % 2 == 0, 40, 50)
    labels = np.r_[np.full(len(road), 40), np.full(len(wall), 50), checker].astype(np.uint16)
    return np.concatenate([road, wall, patch]), labels


def test_labels_come_from_the_map_where_it_agrees_and_are_zero_where_uncertain():
    mp, lab = _labelled_map()
    pts = np.array([[5.0, 0.0, -1.65],  # on the road
                    [10.02, 0.5, 0.0],  # on the wall
                    [21.0, 1.0, -1.7],  # the checkerboard: road and wall votes mixed
                    [5.0, 0.0, 3.0],  # far above everything: no map point within the radius
                    [5.0, 3.3, -1.7]])  # 0.4 m beside the road's edge: 5 of the 8 votes within 0.45 m
    cfg = LabelConfig(k=8, radius=0.45, min_agreement=0.75)
    labels, conf = vote_labels(pts, mp, lab, cfg)
    assert labels.dtype == np.uint32
    np.testing.assert_array_equal(labels, [40, 50, 0, 0, 0])
    assert conf[0] == conf[1] == 1.0 and 0 < conf[2] < 0.75 and conf[3] == 0.0 and conf[4] == 5 / 8
    loose = vote_labels(pts, mp, lab, cfg.model_copy(update={"min_agreement": 0.5}))[0]
    assert loose[2] in (40, 50) and loose[4] == 40  # the looser threshold takes half the votes
    empty = vote_labels(pts, mp[:0], lab[:0], cfg)
    assert (empty[0] == 0).all() and (empty[1] == 0).all()
    with pytest.raises(ValueError, match="labels"):
        vote_labels(pts, mp, lab[:5], cfg)


def test_fuse_adds_only_confident_points_and_counts_the_share_kept():
    from lidpm_data.drive.fusion import fuse

    rng = np.random.default_rng(3)
    obs = np.concatenate([_plane(4000), rng.uniform([-20, -20, -1.5], [20, 20, 2.0], (2000, 3))])
    comp = rng.uniform([-30, -30, -1.6], [30, 30, 3.0], (3000, 3))
    confident = rng.random(len(comp)) < 0.4
    labels = np.full(len(obs), 7, np.uint32)
    comp_labels = np.where(rng.random(len(comp)) < 0.5, 40, 0).astype(np.uint32)
    every = fuse(obs, comp, labels=labels)
    some = fuse(obs, comp, labels=labels, confident=confident, completed_labels=comp_labels)
    assert some.stats["near"] == every.stats["near"] and some.stats["free"] == every.stats["free"]
    assert some.stats["added"] + some.stats["unconfident"] == every.stats["added"]
    assert some.stats["kept_share"] == pytest.approx(some.stats["added"] / every.stats["added"], abs=1e-4)
    assert 0.3 < some.stats["kept_share"] < 0.5
    from scipy.spatial import cKDTree

    idx = cKDTree(comp).query(some.xyz[~some.observed])[1]
    assert confident[idx].all()  # nothing unconfident got in
    np.testing.assert_array_equal(some.labels[~some.observed], comp_labels[idx])
    assert some.stats["labelled"] == int((comp_labels[idx] != 0).sum())
    with pytest.raises(Exception, match="confidence flags"):
        fuse(obs, comp, confident=confident[:10])


def test_scene_takes_the_given_labels_for_completed_points_and_zero_without():
    from lidpm_data.drive.scene import COMPLETED, build_scene

    obs = _plane(3000)
    mp, mlab = _labelled_map()
    comp = np.array([[30.0, 0.0, 0.0], [30.0, 3.0, 0.0], [-25.0, 0.0, 1.0]])
    lab = np.full(len(obs), 9, np.uint32)
    given = np.array([40, 0, 50], np.uint32)
    sc = build_scene(obs, mp, scan_labels=lab, map_labels=mlab.astype(np.uint32), completion=comp,
                     completion_labels=given)
    np.testing.assert_array_equal(sc.labels[sc.source == COMPLETED], given)
    bare = build_scene(obs, mp, scan_labels=lab, map_labels=mlab.astype(np.uint32), completion=comp)
    assert (bare.labels[bare.source == COMPLETED] == 0).all()


def test_the_demo_counts_the_target_metrics_the_fused_scene_wins():
    from pipelines.demo import FUSION_TARGETS, fused_verdict

    scan = {"cd": 0.25, "jsd_3d": 0.50, "jsd_bev": 0.46, "iou_0.5": 0.45, "iou_0.2": 0.33, "iou_0.1": 0.231,
            "precision": 85.6, "recall": 34.9, "fscore": 49.6}
    fused = {**scan, "cd": 0.23, "jsd_3d": 0.49, "jsd_bev": 0.45, "iou_0.5": 0.47, "iou_0.2": 0.334,
             "iou_0.1": 0.232, "precision": 80.7, "fscore": 50.4}
    wins, losses = fused_verdict({"scan": scan, "fused": fused})
    assert wins == list(FUSION_TARGETS) and losses == []  # precision is not a target
    wins, losses = fused_verdict({"scan": scan, "fused": {**fused, "iou_0.1": 0.231, "cd": 0.26}})
    assert losses == ["cd", "iou_0.1"] and len(wins) == 5  # a tie is not a win
