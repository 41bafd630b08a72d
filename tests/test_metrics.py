"""PoseErrorMetrics against hand-computed errors, accumulation, and DDP-style state merging."""

from __future__ import annotations

import math

import pytest
import torch

from regnet_pl.geometry import params_to_se3
from regnet_pl.metrics import METRIC_NAMES, LiveChannels, PoseErrorMetrics


def _T(roll=0.0, pitch=0.0, yaw=0.0, x=0.0, y=0.0, z=0.0) -> torch.Tensor:
    """One 4×4 float64 transform from degrees and metres."""
    angles = [math.radians(a) for a in (roll, pitch, yaw)]
    return params_to_se3(torch.tensor([*angles, x, y, z], dtype=torch.float64))


def _random_rigid(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    p = torch.cat([(torch.rand(n, 3, generator=g) - 0.5) * 1.0, torch.randn(n, 3, generator=g)], dim=1)
    return params_to_se3(p.double())


def test_hand_computed_means():
    # residuals: yaw 10° with t = (0.1, -0.2, 0.3); roll -4° with t = (0, 0, -0.5)
    deltas = torch.stack([_T(yaw=10, x=0.1, y=-0.2, z=0.3), _T(roll=-4, z=-0.5)])
    T_gt = _random_rigid(2, seed=0)
    metric = PoseErrorMetrics()
    metric.update(T_gt[:1] @ deltas[:1], T_gt[:1])  # T_est = T_gt · Δ, so inverse(T_gt) · T_est = Δ
    metric.update(T_gt[1:] @ deltas[1:], T_gt[1:])
    out = metric.compute()
    expected = {
        "roll_deg": 2.0,
        "pitch_deg": 0.0,
        "yaw_deg": 5.0,
        "x_m": 0.05,
        "y_m": 0.1,
        "z_m": 0.4,
        "angle_deg": 7.0,
        "translation_m": (math.sqrt(0.01 + 0.04 + 0.09) + 0.5) / 2,
        "rotation_mae_deg": 7.0 / 3,
        "translation_mae_m": 0.55 / 3,
    }
    assert set(out) == set(METRIC_NAMES) == set(expected)
    for name, value in expected.items():
        assert out[name].dtype == torch.float64
        assert out[name].item() == pytest.approx(value, abs=1e-9), name


def test_batches_accumulate_like_one_update():
    T_gt, T_est = _random_rigid(7, seed=1), _random_rigid(7, seed=2)
    split, whole = PoseErrorMetrics(), PoseErrorMetrics()
    split.update(T_est[:3], T_gt[:3])
    split.update(T_est[3:], T_gt[3:])
    whole.update(T_est, T_gt)
    a, b = split.compute(), whole.compute()
    for name in METRIC_NAMES:
        torch.testing.assert_close(a[name], b[name])


def test_merge_state_is_a_sum_like_ddp_ranks():
    """Two "ranks" with unequal batch counts combine to the mean over all items (sum reduction)."""
    T_gt, T_est = _random_rigid(5, seed=3), _random_rigid(5, seed=4)
    rank0, rank1, single = PoseErrorMetrics(), PoseErrorMetrics(), PoseErrorMetrics()
    rank0.update(T_est[:1], T_gt[:1])
    rank1.update(T_est[1:], T_gt[1:])
    rank0.merge_state(rank1)
    single.update(T_est, T_gt)
    merged, expected = rank0.compute(), single.compute()
    for name in METRIC_NAMES:
        torch.testing.assert_close(merged[name], expected[name])


def test_reset_and_float32_input():
    metric = PoseErrorMetrics()
    metric.update(_T(yaw=30)[None], torch.eye(4, dtype=torch.float64)[None])
    metric.reset()
    metric.update(_T(pitch=3)[None].float(), torch.eye(4)[None])
    out = metric.compute()
    assert out["pitch_deg"].item() == pytest.approx(3.0, abs=1e-4)
    assert out["yaw_deg"].item() == pytest.approx(0.0, abs=1e-4)


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="T_est and T_gt must both be B×4×4"):
        PoseErrorMetrics().update(torch.eye(4).expand(2, 4, 4), torch.eye(4).expand(3, 4, 4))


def test_live_channels_counts_channels_positive_anywhere_and_merges_by_max():
    a = torch.zeros(2, 4, 3, 5)
    a[1, 0, 2, 4] = 0.5  # channel 0 fires once, in one pixel of one item
    b = torch.zeros(1, 4, 3, 5)
    b[0, 2] = 1.0
    live = LiveChannels(4)
    live.update(a)
    assert live.compute() == pytest.approx(0.25)
    live.update(b)
    assert live.compute() == pytest.approx(0.5)  # channels 0 and 2; 1 and 3 never fired
    live.reset()
    assert live.compute() == 0
    rank0, rank1 = LiveChannels(4), LiveChannels(4)
    rank0.update(a)
    rank1.update(torch.tensor([0, 0, 0, 2.0]).view(1, 4, 1, 1))
    rank0.merge_state(rank1)  # what DDP's max reduction does
    assert rank0.compute() == pytest.approx(0.5)  # channels 0 and 3


def test_live_channels_rejects_features_of_another_layer():
    with pytest.raises(ValueError, match=r"expected B×4×H×W, got \(2, 3, 5, 5\)"):
        LiveChannels(4).update(torch.zeros(2, 3, 5, 5))
    with pytest.raises(ValueError, match="channels must be >= 1"):
        LiveChannels(0)


def test_live_channels_counts_a_channel_positive_once_even_if_its_mean_is_negative():
    """"> 0 at least once": the peak, not the mean (equal for ReLU outputs; not for a LeakyReLU or a BN output)."""
    features = torch.full((2, 3, 4, 4), -1.0)
    features[1, 0, 3, 3] = 0.25  # channel 0: one positive value among 31 negatives
    live = LiveChannels(3)
    live.update(features)
    assert live.compute() == pytest.approx(1 / 3)


def test_random_residuals_against_a_float64_oracle():
    """Per-axis MAEs, geodesic angle and translation norm of inverse(T_gt) · T_est, written independently: the
    angle as arccos((tr R - 1) / 2), the Euler angles by scipy (R = Rz(yaw) Ry(pitch) Rx(roll), extrinsic xyz)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    T_gt, T_est = _random_rigid(6, seed=5), _random_rigid(6, seed=6)
    E = np.linalg.inv(T_gt.numpy()) @ T_est.numpy()
    R, t = E[:, :3, :3], E[:, :3, 3]
    angle = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    rpy = np.abs(Rotation.from_matrix(R).as_euler("xyz", degrees=True))
    assert angle.min() > 5  # residuals far from the identity
    metric = PoseErrorMetrics()
    metric.update(T_est, T_gt)
    out = metric.compute()
    expected = {"roll_deg": rpy[:, 0].mean(), "pitch_deg": rpy[:, 1].mean(), "yaw_deg": rpy[:, 2].mean(),
                "x_m": np.abs(t[:, 0]).mean(), "y_m": np.abs(t[:, 1]).mean(), "z_m": np.abs(t[:, 2]).mean(),
                "angle_deg": angle.mean(), "translation_m": np.linalg.norm(t, axis=1).mean(),
                "rotation_mae_deg": rpy.mean(), "translation_mae_m": np.abs(t).mean()}
    for name, value in expected.items():
        assert out[name].item() == pytest.approx(value, abs=1e-9), name


def test_nan_before_any_update_and_leading_dimensions_count_every_item():
    assert all(torch.isnan(v) for v in PoseErrorMetrics().compute().values())
    T_gt, T_est = _random_rigid(6, seed=7), _random_rigid(6, seed=8)
    flat, nested = PoseErrorMetrics(), PoseErrorMetrics()
    flat.update(T_est, T_gt)
    nested.update(T_est.view(2, 3, 4, 4), T_gt.view(2, 3, 4, 4))  # P×B items, as the protocol's passes
    a, b = flat.compute(), nested.compute()
    for name in METRIC_NAMES:
        torch.testing.assert_close(a[name], b[name])


def test_a_batch_of_3x3_rotations_is_refused_with_the_shapes():
    with pytest.raises(ValueError, match=r"T_est and T_gt must both be B×4×4, got \(2, 3, 3\) and \(2, 3, 3\)"):
        PoseErrorMetrics().update(torch.eye(3).expand(2, 3, 3), torch.eye(3).expand(2, 3, 3))


def test_live_channels_watch_updates_on_each_forward_until_removed():
    layer = torch.nn.ReLU()
    live = LiveChannels(4)
    handle = live.watch(layer)
    x = torch.full((1, 4, 2, 2), -1.0)
    x[0, 1] = 1.0
    layer(x)
    assert live.compute() == pytest.approx(0.25)
    handle.remove()
    layer(torch.ones(1, 4, 2, 2))  # no longer watched
    assert live.compute() == pytest.approx(0.25)


def test_live_channels_refuses_features_without_a_batch_dimension():
    with pytest.raises(ValueError, match=r"expected B×4×H×W, got \(2, 4, 5\)"):
        LiveChannels(4).update(torch.zeros(2, 4, 5))


def test_live_channels_watch_reads_the_layer_output_not_its_input():
    """The hook updates with the layer's output: a 1×1 convolution that negates its input makes the channels that
    were negative the live ones (for a ReLU both have the same positive entries, so it cannot tell them apart)."""
    layer = torch.nn.Conv2d(4, 4, 1, bias=False)
    with torch.no_grad():
        layer.weight.copy_(-torch.eye(4).view(4, 4, 1, 1))
    live = LiveChannels(4)
    live.watch(layer)
    x = torch.full((1, 4, 2, 2), -1.0)
    x[0, 1] = 1.0
    layer(x)
    assert live.compute() == pytest.approx(0.75)  # channels 0, 2, 3 (the input has only channel 1 positive)



def test_torchmetrics_tracker_keeps_the_epoch_with_the_most_live_channels():
    """``higher_is_better`` is what torchmetrics' MetricTracker (and a user's tooling on it) picks the best epoch
    by: the live fraction is best high."""
    from torchmetrics.wrappers import MetricTracker

    live = MetricTracker(LiveChannels(4))
    for alive in (1, 3, 2):  # epoch 1 has the most live channels
        live.increment()
        x = -torch.ones(1, 4, 1, 1)
        x[0, :alive] = 1.0
        live.update(x)
    best, which = live.best_metric(return_step=True)
    assert which == 1 and best == pytest.approx(0.75)


def test_pose_errors_declare_lower_is_better():
    # MetricTracker cannot track a metric whose compute() is a dict, so the declaration torchmetrics' tools read
    # is pinned as it stands: errors are best low
    assert PoseErrorMetrics.higher_is_better is False and LiveChannels.higher_is_better is True
