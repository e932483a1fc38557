import numpy as np
import pytest

from lidarnav.eval.staleness import format_tables, process_noise, staleness, traces

# four frames a metre apart, K = 2; the car drives straight to metre 1, then at 0.02 1/m
D = [0.0, 1.0, 2.0, 3.0]
KAPPA = [0.0, 0.0, 0.02, 0.02]
X = [[0.01, 0.0], [0.0, 0.03], [0.02, 0.0], [0.05, 9.0]]
VAR = [[1e-5, 5e-5], [2e-5, 6e-5], [3e-5, 7e-5], [4e-5, 8e-5]]


def test_per_lookahead_errors_turns_and_bins_by_hand():
    k0, k1 = staleness(D, X, VAR, KAPPA, bins=2, turn_curvature=0.005)
    # k = 0: errors 0.01, 0, 0, 0.03 against the curvature at the frame itself
    assert (k0.k, k0.distance_m, k0.n) == (0, 0.0, 4)
    assert k0.mse == pytest.approx((1e-4 + 9e-4) / 4)
    assert k0.mean_variance == pytest.approx(2.5e-5)
    assert k0.n_turn == 2  # frames 2 and 3 drive 0.02 1/m
    assert k0.mse_straight == pytest.approx(1e-4 / 2) and k0.mse_turn == pytest.approx(9e-4 / 2)
    assert k0.mean_abs_heading == 0.0
    assert [b.n for b in k0.bins] == [2, 2]
    assert k0.bins[0].mean_variance == pytest.approx(1.5e-5) and k0.bins[0].mse == pytest.approx(5e-5)
    assert k0.bins[1].mean_variance == pytest.approx(3.5e-5) and k0.bins[1].mse == pytest.approx(4.5e-4)
    # k = 1: x_1 of frames 0-2 against the curvature a metre on (0, 0.02, 0.02); frame 3 aims past
    # the trace. Heading turned on the way: 0, 0.01, 0.02 rad (trapezoids of kappa)
    assert k1.n == 3
    assert k1.mse == pytest.approx((0.0 + 0.01 ** 2 + 0.02 ** 2) / 3)
    assert k1.mean_variance == pytest.approx(6e-5)
    assert k1.n_turn == 2 and k1.mse_straight == 0.0 and k1.mse_turn == pytest.approx((1e-4 + 4e-4) / 2)
    assert k1.mean_abs_heading == pytest.approx(0.01)
    assert [b.n for b in k1.bins] == [2, 1]  # variances 5e-5, 6e-5 | 7e-5
    assert k1.bins[0].mse == pytest.approx(5e-5) and k1.bins[1].mse == pytest.approx(4e-4)
    # the slope of MSE - mean Var over the one metre between k = 0 and k = 1
    q = (5e-4 / 3 - 6e-5) - (2.5e-4 - 2.5e-5)
    assert process_noise([k0, k1]) == pytest.approx(q)
    assert "| 1 | 1 | 3 |" in format_tables([k0, k1])


def test_pairs_stay_within_a_segment():
    d = D + D  # a second episode (or a takeover): distance starts again
    one = staleness(D, X, VAR, KAPPA)
    two = staleness(d, X + X, VAR + VAR, KAPPA + KAPPA, segment=[0] * 4 + [1] * 4)
    assert [t.n for t in two] == [2 * t.n for t in one]
    assert [t.mse for t in two] == pytest.approx([t.mse for t in one])
    with pytest.raises(ValueError, match="decreases"):
        staleness(d, X + X, VAR + VAR, KAPPA + KAPPA)


def test_frames_without_variance_give_no_pairs():
    var = np.array(VAR)
    var[0] = np.nan  # a deterministic head's frame
    k0, k1 = staleness(D, X, var, KAPPA)
    assert (k0.n, k1.n) == (3, 2)


def test_traces_of_drive_results_split_at_takeovers():
    trace = {"t": [0.0, 0.1, 0.2, 0.3], "distance": D, "curvature": KAPPA, "prediction": [row[0] for row in X],
             "variance": [row[0] for row in VAR], "predictions": X, "variances": VAR}
    expert = {"t": [0.0], "distance": [0.0], "curvature": [0.0], "prediction": [float("nan")],
              "variance": [float("nan")], "predictions": [[]], "variances": [[]]}
    results = {"results": [{"trace": trace, "interventions": [[0.2, 2.0, 0.0, 0.0]]},
                           {"trace": expert, "interventions": []}]}
    k0, k1 = traces(results)
    assert (k0.n, k1.n) == (4, 2)  # frame 1's x_1 would aim across the takeover at t = 0.2
    with pytest.raises(ValueError, match="no column 'driven'"):
        traces(results, "driven")
    with pytest.raises(ValueError, match="all K predictions"):
        traces({"results": results["results"][1:]})
