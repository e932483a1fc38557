import math

import numpy as np
import pytest

from lidarnav.deploy.fusion import EvidentialFusion


def _nig_with_var(var):
    """NIG parameters whose epistemic variance beta / (nu (alpha - 1)) is var."""
    var = np.asarray(var, dtype=float)
    return np.zeros_like(var), np.ones_like(var), np.full_like(var, 2.0), var


def _drive(fusion, frames, ahead=0.0):
    out = None
    for d, x, var in frames:
        out = fusion.update(d, np.asarray(x, float), None if var is None else _nig_with_var(var), ahead=ahead)
    return out


K = 3


def _outlier_frames():
    # three frames one metre apart; every prediction aims at 0.1 1/m at metre 2, except the
    # current frame's x_0, an outlier (a LiDAR failure) with a huge variance
    return [
        (0.0, [0.0, 0.0, 0.1], [1.0, 1.0, 0.01]),
        (1.0, [0.0, 0.1, 0.0], [1.0, 0.01, 1.0]),
        (2.0, [5.0, 0.0, 0.0], [1e6, 1.0, 1.0]),
    ]


def test_evidential_ignores_unsure_outlier_uniform_does_not():
    ev = _drive(EvidentialFusion(K, mode="evidential"), _outlier_frames())
    uni = _drive(EvidentialFusion(K, mode="uniform"), _outlier_frames())
    none = _drive(EvidentialFusion(K, mode="none"), _outlier_frames())
    lam = np.array([1e-6, 100.0, 100.0])
    assert ev.control == pytest.approx((lam @ [5.0, 0.1, 0.1]) / lam.sum(), rel=1e-12)
    assert abs(ev.control - 0.1) < 1e-6 and ev.n == 3
    assert ev.variance == pytest.approx(1.0 / lam.sum())
    assert uni.control == pytest.approx((5.0 + 0.1 + 0.1) / 3)
    assert none.control == 5.0 and none.n == 1


def test_weighted_mean_is_not_the_papers_doubly_normalised_sum():
    ev = _drive(EvidentialFusion(2), [(0.0, [0.0, 0.4], [1.0, 1.0]), (1.0, [0.2, 0.0], [3.0, 1.0])])
    # lambda = (1/3, 1): weighted mean (0.2/3 + 0.4) / (4/3) = 0.35; the pseudo-code's
    # sum(lambda_hat x) / n would give 0.175
    assert ev.control == pytest.approx(0.35)


def test_start_up_and_reset_use_only_what_exists():
    f = EvidentialFusion(K)
    first = f.update(0.0, np.array([0.3, 9.0, 9.0]), _nig_with_var([2.0, 1.0, 1.0]))
    assert first.control == 0.3 and first.n == 1
    second = f.update(1.0, np.array([0.1, 9.0, 9.0]), _nig_with_var([1.0, 1.0, 1.0]))
    assert second.n == 2 and second.control == pytest.approx(9.0 * 0.5 + 0.1 * 0.5)
    f.reset()
    after = f.update(2.0, np.array([0.2, 7.0, 7.0]), _nig_with_var([1.0, 1.0, 1.0]))
    assert after.control == 0.2 and after.n == 1


def test_skipped_bins_contribute_nothing():
    f = EvidentialFusion(4, mode="uniform")
    f.update(0.0, np.array([0.0, 1.0, 2.0, 3.0]))
    out = f.update(2.2, np.array([10.0, 11.0, 12.0, 13.0]))  # bins 1 skipped, now bin 2
    # X(2) = {x_0(2), x_2(0)} = {10, 2}
    assert out.n == 2 and out.control == pytest.approx(6.0)
    out = f.update(4.9, np.array([20.0, 21.0, 22.0, 23.0]))  # bin 5: X = {x_0(5), x_3(2)}
    assert out.n == 2 and out.control == pytest.approx((20.0 + 13.0) / 2)


def test_latest_frame_in_a_bin_stands_for_it_and_old_bins_expire():
    f = EvidentialFusion(2, mode="uniform", spacing=2.0)
    f.update(0.0, np.array([0.0, 1.0]))
    f.update(0.9, np.array([0.0, 3.0]))  # still bin 0 (spacing 2 m): replaces the first
    assert f.update(2.0, np.array([5.0, 0.0])).control == pytest.approx(4.0)
    out = f.update(6.0, np.array([7.0, 0.0]))
    assert out.n == 1 and out.control == 7.0


def test_frame_without_evidence_gets_no_weight_and_keeps_its_bins_prediction():
    f = EvidentialFusion(2)
    f.update(0.0, np.array([0.0, 0.4]), _nig_with_var([1.0, 1.0]))
    # a repeated scan in a new bin: evidential fusion falls back on the earlier prediction
    out = f.update(1.0, np.array([3.0, 3.0]), _nig_with_var([1e-4, 1e-4]), evidence=False)
    assert out.control == pytest.approx(0.4) and out.n == 2
    # in the same bin as a real frame it does not replace that frame's prediction
    out = f.update(1.4, np.array([5.0, 5.0]), _nig_with_var([1e-4, 1e-4]), evidence=False)
    assert out.control == pytest.approx(0.4)
    # with no other member, the unweighted mean of what there is
    g = EvidentialFusion(2)
    lone = g.update(0.0, np.array([0.7, 0.1]), _nig_with_var([1.0, 1.0]), evidence=False)
    assert lone.control == 0.7 and lone.variance == math.inf
    uni = EvidentialFusion(2, mode="uniform")
    uni.update(0.0, np.array([0.0, 0.4]), _nig_with_var([1.0, 1.0]))
    assert uni.update(1.0, np.array([3.0, 3.0]), _nig_with_var([1.0, 1.0]), evidence=False).control == pytest.approx(1.7)


def test_predictive_variance_option_changes_weights():
    # same epistemic variance, different nu: predictive var = epi * (1 + nu) differs
    nig_a = (np.zeros(2), np.array([1.0, 1.0]), np.array([2.0, 2.0]), np.array([1.0, 1.0]))
    nig_b = (np.zeros(2), np.array([9.0, 9.0]), np.array([2.0, 2.0]), np.array([9.0, 9.0]))
    for variance, expected in (("epistemic", 0.5), ("predictive", (1 / 2) / (1 / 2 + 1 / 10))):
        f = EvidentialFusion(2, variance=variance)
        f.update(0.0, np.array([0.0, 0.0]), nig_b)
        out = f.update(1.0, np.array([1.0, 0.0]), nig_a)  # X = {1.0 (var a), 0.0 (var b)}
        assert out.control == pytest.approx(expected)


def test_bad_input_raises():
    f = EvidentialFusion(2)
    with pytest.raises(ValueError):
        f.update(0.0, np.zeros(3), _nig_with_var([1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="NIG"):
        f.update(0.0, np.zeros(2), None)
    with pytest.raises(ValueError):
        f.update(math.nan, np.zeros(2), _nig_with_var([1.0, 1.0]))
    with pytest.raises(ValueError, match="variance"):
        f.update(0.0, np.zeros(2), (np.zeros(2), np.ones(2), np.array([0.5, 2.0]), np.ones(2)))
    f.update(5.0, np.zeros(2), _nig_with_var([1.0, 1.0]))
    with pytest.raises(ValueError, match="back"):
        f.update(2.0, np.zeros(2), _nig_with_var([1.0, 1.0]))
    with pytest.raises(ValueError):
        EvidentialFusion(2, mode="median")


def test_ahead_fuses_the_predictions_for_the_place_further_on():
    # at metre 1, one metre ahead is metre 2: X(2) = {x_1(1), x_2(0)}; x_0(1) aims at metre 1
    frames = [(0.0, [9.0, 9.0, 0.3], [1.0, 1.0, 4.0]), (1.0, [9.0, 0.1, 9.0], [1.0, 1.0, 1.0])]

    def fused(mode, ahead):
        return _drive(EvidentialFusion(K, mode=mode), frames, ahead)

    assert fused("none", 1.0).control == 0.1 and fused("none", 0.0).control == 9.0
    assert fused("uniform", 1.0).control == pytest.approx(0.2) and fused("uniform", 1.0).n == 2
    assert fused("evidential", 1.0).control == pytest.approx((0.1 * 1.0 + 0.3 * 0.25) / 1.25)
    assert fused("none", 2.0).control == 9.0 and fused("none", 2.0).n == 1  # x_2(1) alone
    # X(2) holds this frame's x_1 (made here) and x_2(0) (made a metre back)
    assert fused("none", 1.0).age_m == 0.0 and fused("uniform", 1.0).age_m == pytest.approx(0.5)
    assert fused("evidential", 1.0).age_m == pytest.approx(0.25 / 1.25)
    with pytest.raises(ValueError, match="ahead"):
        fused("none", 2.5)  # beyond the last lookahead


def test_a_lead_between_bins_interpolates_the_fused_controls_of_the_two():
    frames = [(0.0, [9.0, 9.0, 0.3], [1.0, 1.0, 4.0]), (1.0, [0.5, 0.1, 0.7], [1.0, 1.0, 1.0])]

    def fused(mode, ahead):
        return _drive(EvidentialFusion(K, mode=mode), frames, ahead)

    # without fusion: this frame's own plan read between its lookaheads, 0.25 of the way to x_1
    assert fused("none", 0.25).control == pytest.approx(0.75 * 0.5 + 0.25 * 0.1)
    assert fused("none", 1.5).control == pytest.approx(0.5 * 0.1 + 0.5 * 0.7)
    # X(2) = {x_1(1), x_2(0)} and X(3) = {x_2(1)}: 0.4 of the way from the first to the second
    x2 = (0.1 * 1.0 + 0.3 * 0.25) / 1.25
    ev = fused("evidential", 1.4)
    assert ev.control == pytest.approx(0.6 * x2 + 0.4 * 0.7)
    assert ev.n == 2 and fused("evidential", 1.6).n == 1
    assert ev.age_m == pytest.approx(0.6 * 0.25 / 1.25)
    # the lead is counted from this frame's bin, not rounded from d + ahead: a car just short of
    # a bin edge commands the same plan as one just past it
    near_edge = EvidentialFusion(K, mode="none")
    assert near_edge.update(1.49, np.array([0.0, 1.0, 2.0]), ahead=0.5).control == pytest.approx(0.5)


def test_age_is_the_weighted_distance_back_the_fused_predictions_were_made():
    ev = _drive(EvidentialFusion(K, mode="evidential"), _outlier_frames())
    lam = np.array([1e-6, 100.0, 100.0])  # x_0(2) made here, x_1(1) 1 m back, x_2(0) 2 m back
    assert ev.age_m == pytest.approx((lam @ [0.0, 1.0, 2.0]) / lam.sum(), rel=1e-9)
    assert _drive(EvidentialFusion(K, mode="uniform"), _outlier_frames()).age_m == pytest.approx(1.0)
    assert _drive(EvidentialFusion(K, mode="none"), _outlier_frames()).age_m == 0.0
    spaced = EvidentialFusion(K, spacing=2.0, mode="uniform")
    out = _drive(spaced, [(0.0, [0.0] * K, [1.0] * K), (2.0, [0.0] * K, [1.0] * K)])
    assert out.age_m == pytest.approx(1.0)  # members made 0 and 2 m back


def test_window_fuses_only_what_was_predicted_within_it():
    # 5 m/s at 10 Hz: two frames a bin; every frame predicts k for lookahead k
    frames = [(0.5 * i, 0.1 * i) for i in range(21)]  # (d, t); the last two share a bin

    def last(window, mode="uniform", repeat_last=False):
        fusion = EvidentialFusion(K + 3, mode=mode, window_s=window)
        for i, (d, t) in enumerate(frames):
            out = fusion.update(d, np.arange(K + 3.0), _nig_with_var(np.ones(K + 3)), t=t,
                                evidence=not (repeat_last and i == len(frames) - 1))
        return out

    full = last(None)
    assert full.n == K + 3 and full.control == pytest.approx(np.mean(np.arange(K + 3)))
    # the bins 0, 1, 2 m back hold the frames of 0, 0.2, 0.4 s back (the latest in each bin)
    short = last(0.45)
    assert short.n == 3 and short.control == pytest.approx(1.0) and short.age_m == pytest.approx(1.0)
    assert last(0.45, "evidential").control == pytest.approx(1.0)
    # a window shorter than a frame keeps the current bin's member, even one from a repeated scan's bin
    assert last(0.01).n == 1 and last(0.01, repeat_last=True).n == 1
    with pytest.raises(ValueError, match="time"):
        EvidentialFusion(K, window_s=1.0).update(0.0, np.zeros(K), _nig_with_var(np.ones(K)))
    with pytest.raises(ValueError, match="window"):
        EvidentialFusion(K, window_s=0.0)
