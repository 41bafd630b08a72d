"""Temporal filters on SE(3): known medians and means, outlier rejection, the online window."""

from __future__ import annotations

import math

import pytest
import roma
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from regnet_pl.filtering import (
    OnlineFilter,
    estimated_decalibrations,
    filter_estimates,
    mean_se3,
    median_se3,
    sliding_filter,
)
from regnet_pl.geometry import params_to_se3, pose_error, se3_from_Rt, se3_inverse, se3_to_params

# a camera-from-LiDAR rotation near 90° in pitch, where Euler angles of Ĥ itself would break down
T_REF = torch.tensor([[0.0, -1.0, 0.0, 0.06], [0.0, 0.0, -1.0, -0.07], [1.0, 0.0, 0.0, -0.27],
                      [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)


def _T(*params: float) -> torch.Tensor:
    p = torch.tensor(params, dtype=torch.float64)
    return params_to_se3(torch.cat([torch.deg2rad(p[:3]), p[3:]]))


def _estimates(phis: torch.Tensor) -> torch.Tensor:
    """Per-frame estimates Ĥ_i whose estimated decalibrations are exactly ``phis`` (Ĥ = T_ref·φ̂⁻¹)."""
    return T_REF @ se3_inverse(phis)


def test_median_of_known_parameters():
    phis = torch.stack([_T(1, -2, 3, 0.1, 0.2, -0.3), _T(2, -1, 5, 0.3, 0.1, -0.1),
                        _T(4, -3, 4, 0.2, 0.5, -0.2)])
    torch.testing.assert_close(se3_to_params(median_se3(phis)),
                               se3_to_params(_T(2, -2, 4, 0.2, 0.2, -0.2)), atol=1e-12, rtol=0)
    # an even count averages the two middle values
    torch.testing.assert_close(median_se3(phis[:2])[:3, 3],
                               torch.tensor([0.2, 0.15, -0.2], dtype=torch.float64))


def test_mean_of_known_transforms():
    # rotations ±a about one axis: chordal mean is the identity; translations average
    phis = torch.stack([_T(0, 0, 10, 1, 0, 0), _T(0, 0, -10, 0, 2, 0)])
    torch.testing.assert_close(mean_se3(phis), _T(0, 0, 0, 0.5, 1, 0), atol=1e-12, rtol=0)
    # equal rotations: the mean is that rotation exactly
    same = _T(5, -7, 12, 0, 0, 0).expand(4, 4, 4)
    torch.testing.assert_close(mean_se3(same), same[0], atol=1e-12, rtol=0)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3), st.floats(-0.3, 0.3))
def test_chordal_mean_is_invariant_to_a_common_rotation(rotvec, spread):
    R0 = roma.rotvec_to_rotmat(torch.tensor(rotvec, dtype=torch.float64))
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    Rs = roma.rotvec_to_rotmat(torch.stack([axis * spread * k for k in (-1.0, 0.2, 1.5)]))
    T = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    T[:, :3, :3] = Rs
    left = T.clone()
    left[:, :3, :3] = R0 @ Rs
    torch.testing.assert_close(mean_se3(left)[:3, :3], R0 @ mean_se3(T)[:3, :3], atol=1e-10, rtol=0)


def test_a_single_estimate_comes_back_unchanged():
    T_hat = _estimates(_T(3, 4, -5, 0.2, -0.1, 0.4))[None]
    for method in ("median", "mean"):
        torch.testing.assert_close(filter_estimates(T_hat, T_REF, method), T_hat[0], atol=1e-12, rtol=0)


def test_median_rejects_outliers_the_mean_does_not():
    truth = _T(6, -4, 2, 0.3, -0.2, 0.1)
    T_gt = T_REF @ se3_inverse(truth)
    noise = [(0.1, -0.1, 0.05, 0.01, -0.01, 0.0), (-0.1, 0.05, -0.05, -0.01, 0.0, 0.01), (0, 0, 0, 0, 0, 0),
             (0.05, 0.0, 0.1, 0.0, 0.01, -0.01), (-0.05, 0.1, -0.1, 0.01, 0.0, 0.0)]
    good = [truth @ _T(*n) for n in noise]
    outliers = [_T(40, -30, 60, 2.0, -1.5, 3.0), _T(-50, 20, -40, -3.0, 2.0, -2.0)]
    T_hat = _estimates(torch.stack(good + outliers))
    med = pose_error(filter_estimates(T_hat, T_REF, "median"), T_gt)
    mean = pose_error(filter_estimates(T_hat, T_REF, "mean"), T_gt)
    assert med["angle_deg"] < 0.15 and med["translation_m"] < 0.02
    assert mean["angle_deg"] > 5 and mean["translation_m"] > 0.3


def test_filters_work_relative_to_the_reference_not_on_raw_euler_angles():
    """Estimates spread symmetrically around T_ref (pitch -90°, Euler angles' singularity): the filters
    must return T_ref, which a per-parameter median of Ĥ's own Euler angles does not."""
    spread = [_T(a, -a, 2 * a, 0.05 * a, 0.0, -0.02 * a) for a in (1.0, 2.0)]
    mirrored = [se3_from_Rt(p[:3, :3].T, -p[:3, 3]) for p in spread]
    phis = torch.stack([torch.eye(4, dtype=torch.float64)] + spread + mirrored)
    T_hat = _estimates(phis)
    for method in ("median", "mean"):
        err = pose_error(filter_estimates(T_hat, T_REF, method), T_REF)
        assert err["angle_deg"] < 1e-9 and err["translation_m"] < 1e-12, method
    naive = params_to_se3(se3_to_params(T_hat).median(dim=0).values)
    assert pose_error(naive, T_REF)["angle_deg"] > 1.0


@pytest.mark.parametrize("method", ["median", "mean"])
def test_batched_leading_dimensions(method):
    """P×S batches as the evaluation protocol filters them: each item its own φ̂_i and its own T_ref, and every
    output is the filter of that item alone (an item paired with another's T_ref or frames would show)."""
    g = torch.Generator().manual_seed(0)
    P, S, F = 2, 4, 5
    scale = torch.tensor([0.2, 0.2, 0.2, 0.5, 0.5, 0.5], dtype=torch.float64)
    T_ref = T_REF @ params_to_se3((torch.rand(P, S, 6, generator=g, dtype=torch.float64) * 2 - 1) * scale)
    phis = params_to_se3((torch.rand(P, S, F, 6, generator=g, dtype=torch.float64) * 2 - 1) * scale)
    T_hat = T_ref.unsqueeze(-3) @ se3_inverse(phis)
    out = filter_estimates(T_hat, T_ref, method)
    assert out.shape == (P, S, 4, 4) and out.dtype == torch.float64
    reduce = {"median": median_se3, "mean": mean_se3}[method]
    for i in range(P):
        for j in range(S):
            alone = filter_estimates(T_hat[i, j], T_ref[i, j], method)
            torch.testing.assert_close(out[i, j], alone, atol=1e-12, rtol=0)
            torch.testing.assert_close(out[i, j], T_ref[i, j] @ se3_inverse(reduce(phis[i, j])), atol=1e-12, rtol=0)
    # the items differ, so a mix-up could not pass unseen
    flat = out.reshape(-1, 16)
    assert torch.cdist(flat, flat).add(torch.eye(P * S, dtype=torch.float64)).min() > 1e-2


def test_estimated_decalibrations_invert_the_correction():
    phi = _T(7, -3, 1, 0.4, 0.0, -0.2)
    torch.testing.assert_close(estimated_decalibrations(_estimates(phi[None]), T_REF)[0], phi,
                               atol=1e-12, rtol=0)


def test_online_filter_window():
    """Window 3 over a step in the decalibration: the output follows the last three frames only."""
    phis = torch.stack([_T(0, 0, 0, 0.0, 0, 0)] * 3 + [_T(0, 0, 3, 0.3, 0, 0)] * 4)
    T_hat = _estimates(phis)
    out = sliding_filter(T_hat, T_REF, window=3, method="mean")
    est = se3_to_params(estimated_decalibrations(out, T_REF))
    expected_x = torch.tensor([0, 0, 0, 0.1, 0.2, 0.3, 0.3], dtype=torch.float64)
    torch.testing.assert_close(est[:, 3], expected_x, atol=1e-12, rtol=0)
    assert est[:, 2][:3].abs().max() < 1e-12 and abs(math.degrees(est[-1, 2]) - 3) < 1e-9
    # frame by frame gives the same as the whole sequence at once
    f = OnlineFilter(T_REF, window=3, method="mean")
    streamed = torch.stack([f.update(T) for T in T_hat])
    torch.testing.assert_close(streamed, out)
    median = sliding_filter(T_hat, T_REF, window=3, method="median")
    torch.testing.assert_close(se3_to_params(estimated_decalibrations(median, T_REF))[:, 3],
                               torch.tensor([0, 0, 0, 0, 0.3, 0.3, 0.3], dtype=torch.float64),
                               atol=1e-12, rtol=0)
    f.reset()
    torch.testing.assert_close(f.update(T_hat[0]), T_hat[0], atol=1e-12, rtol=0)


@pytest.mark.parametrize("method", ["mean", "median"])
def test_a_non_finite_estimate_is_left_out_of_the_window_regression(method):
    # regression: one NaN estimate made the next `window` outputs NaN, which `regnet monitor` read as "ok"
    phis = torch.stack([_T(0, 0, 1, 0.1, 0, 0)] * 5)
    T_hat = _estimates(phis)
    T_hat[1] = float("nan")
    f = OnlineFilter(T_REF, window=3, method=method)
    out = f.update(T_hat)
    assert torch.isfinite(out).all() and len(f) == 3
    torch.testing.assert_close(out, T_hat[[0, 0, 2, 3, 4]], atol=1e-12, rtol=0)
    # before any finite estimate there is nothing to filter: NaN, not the reference
    g = OnlineFilter(T_REF, window=3, method=method)
    assert torch.isnan(g.update(T_hat[1])).all() and len(g) == 0
    assert g.update(T_hat[:0]).shape == (0, 4, 4)


def test_bad_arguments():
    with pytest.raises(ValueError, match="filter method must be one of"):
        filter_estimates(T_REF[None], T_REF, "mode")
    with pytest.raises(ValueError, match="window must be a positive number"):
        OnlineFilter(T_REF, 0)
    with pytest.raises(ValueError, match="T_ref: expected"):
        filter_estimates(T_REF[None, None], T_REF, "median")


def test_defaults_are_the_papers_median_offline_and_moving_average_online():
    """filter_estimates defaults to the per-parameter median (the paper's best over a sequence), the online filters
    to the mean (its moving average); on data with an outlier the two differ, so a swapped default would show."""
    phis = torch.stack([_T(1, 0, 0, 0.1, 0, 0), _T(2, 0, 0, 0.2, 0, 0), _T(30, 0, 0, 2.0, 0, 0)])
    T_hat = _estimates(phis)
    median, mean = (filter_estimates(T_hat, T_REF, m) for m in ("median", "mean"))
    assert pose_error(median, mean)["translation_m"] > 0.5
    torch.testing.assert_close(filter_estimates(T_hat, T_REF), median, atol=0, rtol=0)
    torch.testing.assert_close(sliding_filter(T_hat, T_REF, 3), sliding_filter(T_hat, T_REF, 3, "mean"), atol=0, rtol=0)
    assert OnlineFilter(T_REF, 3).method == "mean"
    torch.testing.assert_close(OnlineFilter(T_REF, 3).update(T_hat)[-1], mean, atol=1e-12, rtol=0)


def test_median_of_float32_transforms_is_computed_in_float64():
    phis = torch.stack([_T(1, -2, 3, 0.1, 0.2, -0.3), _T(2, -1, 5, 0.3, 0.1, -0.1), _T(4, -3, 4, 0.2, 0.5, -0.2)])
    out = median_se3(phis.float())
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, median_se3(phis), atol=1e-6, rtol=0)


@pytest.mark.parametrize("window", [True, 2.5, -1])
def test_a_window_that_is_not_a_positive_whole_number_of_frames_is_refused(window):
    with pytest.raises(ValueError, match="window must be a positive number of frames"):
        OnlineFilter(T_REF, window)


def test_an_empty_sequence_is_refused():
    with pytest.raises(ValueError, match=r"T_hat: expected ...×F×4×4 with F >= 1, got \(0, 4, 4\)"):
        filter_estimates(T_REF[None][:0], T_REF, "median")
