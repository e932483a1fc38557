import numpy as np
import pytest

from lidarnav.deploy.fusion import DEFAULT_PROCESS_NOISE, FUSION_MODES, EvidentialFusion
from lidarnav.eval.commands import FUSIONS


def _nig_with_var(var):
    """NIG parameters whose epistemic variance beta / (nu (alpha - 1)) is var."""
    var = np.asarray(var, dtype=float)
    return np.zeros_like(var), np.ones_like(var), np.full_like(var, 2.0), var


def _drive(fusion, frames, ahead=0.0):
    return [fusion.update(d, np.asarray(x, float), _nig_with_var(var), ahead=ahead) for d, x, var in frames]


def test_an_old_prediction_weighs_less_than_a_fresh_one_of_equal_variance():
    # K = 10: a frame at 0 m whose x_9 aims at metre 9, then the car's next frame at 9 m (the bins
    # between skipped): X(9) = {x_0(9), x_9(0)}, both of variance v, the old one made 9 m back
    v, q = 1e-6, 1e-6
    frames = [(0.0, [0.0] * 10, [v] * 10), (9.0, [0.1] + [0.0] * 9, [v] * 10)]
    paper = _drive(EvidentialFusion(10, mode="evidential"), frames)[-1]
    aged = _drive(EvidentialFusion(10, mode="evidential-aged", process_noise=q), frames)[-1]
    assert paper.control == pytest.approx(0.05) and paper.age_m == pytest.approx(4.5)
    lam = np.array([1.0 / v, 1.0 / (v + 9.0 * q)])
    assert aged.n == 2
    assert aged.control == pytest.approx(lam @ [0.1, 0.0] / lam.sum(), rel=1e-12)
    assert aged.control > 0.09  # the fresh prediction has ten times the weight of the stale one
    assert aged.variance == pytest.approx(1.0 / lam.sum())
    assert aged.age_m == pytest.approx(lam @ [0.0, 9.0] / lam.sum())


def test_a_blackouts_huge_variance_is_still_ignored():
    # every prediction aims at 0.1 1/m at metre 2 but the current frame's, a blackout's outlier
    frames = [(0.0, [0.0, 0.0, 0.1], [1.0, 1.0, 0.01]),
              (1.0, [0.0, 0.1, 0.0], [1.0, 0.01, 1.0]),
              (2.0, [5.0, 0.0, 0.0], [1e6, 1.0, 1.0])]
    q = 1e-3
    out = _drive(EvidentialFusion(3, mode="evidential-aged", process_noise=q), frames)[-1]
    lam = 1.0 / np.array([1e6, 0.01 + q, 0.01 + 2 * q])
    assert out.control == pytest.approx(lam @ [5.0, 0.1, 0.1] / lam.sum(), rel=1e-12)
    assert abs(out.control - 0.1) < 1e-5 and out.n == 3


def _random_frames(rng, n, step):
    d, frames = 0.0, []
    for _ in range(n):
        d += rng.uniform(0.0, step)
        frames.append((d, rng.normal(0.0, 0.05, 4), 10.0 ** rng.uniform(-8, 0, 4)))
    return frames


@pytest.mark.parametrize("ahead", [0.0, 1.3])
def test_without_process_noise_it_is_the_papers_weighted_mean_exactly(ahead):
    frames = _random_frames(np.random.default_rng(0), 60, 2.5)
    paper = _drive(EvidentialFusion(4, mode="evidential"), frames, ahead)
    aged = _drive(EvidentialFusion(4, mode="evidential-aged", process_noise=0.0), frames, ahead)
    assert aged == paper  # every Fused, field for field


def test_without_motion_between_frames_it_is_the_papers():
    # all frames in one bin: the latest stands for it and nothing older is in X(b)
    frames = [(d, x, var) for d, (_, x, var) in zip([0.0, 0.1, 0.2, 0.4],
                                                   _random_frames(np.random.default_rng(1), 4, 1.0))]
    paper = _drive(EvidentialFusion(4, mode="evidential"), frames)
    aged = _drive(EvidentialFusion(4, mode="evidential-aged", process_noise=1.0), frames)
    assert aged == paper and all(f.n == 1 for f in aged)


def test_process_noise_is_checked_and_the_mode_needs_variances():
    assert DEFAULT_PROCESS_NOISE > 0
    for bad in (-1e-6, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="process noise"):
            EvidentialFusion(4, mode="evidential-aged", process_noise=bad)
    with pytest.raises(ValueError, match="needs the NIG"):
        EvidentialFusion(4, mode="evidential-aged").update(0.0, np.zeros(4))


def test_every_mode_can_be_driven():
    assert set(FUSIONS) == set(FUSION_MODES)
