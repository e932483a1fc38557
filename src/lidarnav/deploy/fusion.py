"""Hybrid Evidential Fusion, the paper's Algorithm 1: fuse the controls predicted for one place.

Each frame the policy predicts controls x_k for the places k lookahead spacings ahead of the
car. Predictions are stored by travelled distance d, binned at the lookahead spacing, so the
control for the current bin b can draw on every earlier prediction that aimed at it:
X(b) = {x_0(b), x_1(b - 1), x_2(b - 2), ..., x_{K-1}(b - K + 1)}, x_k(b') being the k-th output
of the latest frame in bin b'. Fusion modes:
  none        x_0(b), the instantaneous control;
  uniform     the plain mean of X(b);
  evidential  the inverse-variance weighted mean sum(lambda_j x_j) / sum(lambda_j),
              lambda_j = 1 / Var_j;
  evidential-aged (not the paper's)  the same with lambda_j = 1 / (Var_j + q age_j), age_j the
              distance since x_j was made (k_j spacings for the member of lookahead k_j).
The paper's pseudo-code normalises the confidences lambda_j to sum to one and then divides the
weighted sum by the count |X(b)| once more; that is the weighted mean shrunk by 1 / |X(b)|, not a
weighted mean, so we implement the weighted mean itself.

With `ahead` > 0 (not the paper's) the control returned is that for the place `ahead` metres on,
X(b + a) = {x_a(b), x_{a+1}(b - 1), ...} with a = `ahead` in spacings: a steering actuator with
a delay drives a command that much later, and the labels are the curvature the car drove. A lead
falls between bins in general, so the fused controls of the two bins around b + a are
interpolated linearly (without fusion: this frame's prediction at `ahead`, interpolated between
its lookaheads); rounding it to a bin would make the lead jump by a spacing as the car crosses
bin edges.

With `window_s` (not the paper's) only the predictions made within the last window_s seconds are
fused. The buffer spans K spacings of road, and the fused command leans on predictions made about
half of that back (`Fused.age_m`); at low speed that is longer in time than the failures the
fusion bridges, and the command lags the car by as much (at 5 m/s, K = 10 at 1 m: about 1 s).

Algorithm 1 weighs a past prediction by the variance given when it was made, which says nothing
of how stale it has since become: the car has corrected and turned in since, and what it must
drive at b has moved away from what was foreseen. "evidential-aged" adds the predict step of a
Kalman filter: the curvature needed at b is taken to wander as a random walk in distance, so a
prediction made age_j metres back has Var_j + q age_j, q (`process_noise`, curvature variance
per metre) the growth of the squared error with the lookahead that the head's variance does not
show. Ages are counted in bins, as X(b) is; with q = 0, or with all members made in the current
bin, it is the paper's weighted mean. The default q was estimated on dev-split closed-loop drives
(`DEFAULT_PROCESS_NOISE`; `eval.staleness`).

Var is the NIG's epistemic variance beta / (nu (alpha - 1)) (the paper's choice) or the
Student-t predictive variance (option `variance`). Bins the car skips (more than one bin per
frame) simply contribute nothing; after a reset (or at start-up) X(b) holds only what was
predicted since.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from lidarnav.models.evidential import epistemic_var, predictive_var

FusionMode = Literal["none", "uniform", "evidential", "evidential-aged"]
FUSION_MODES = ("none", "uniform", "evidential", "evidential-aged")
WEIGHTED_MODES = ("evidential", "evidential-aged")  # the modes that weigh by the NIG's variance
# q of "evidential-aged", (1/m)^2 per m: eval.staleness.process_noise on 9 dev-split closed-loop
# drives (lidar_hybrid.pt under fusion none, lane-stable on dev-0..2 without failures, 300 m x 3
# seeds, 2.7 km, 2,500+ pairs per k): the least-squares slope over k = 0..9 of the mean squared
# error of x_k made k m back against the curvature commanded where it aimed, less the head's mean
# epistemic variance of x_k, against k metres. Against the curvature the car actually drove it is
# 2.4e-6; against the expert's command at the true pose 3.3e-6. The fit is of the whole buffer:
# the variance falls from k = 0 to 3 while the error grows, and grows past k = 5 as the error levels.
# q depends on the policy and the road: nav_hybrid_fan.pt on the track's junction tour (lead 0.3 s,
# fusion none) gives 2.1e-5 the same way.
DEFAULT_PROCESS_NOISE = 3.3e-6
VarianceKind = Literal["epistemic", "predictive"]
_VARIANCES = {"epistemic": epistemic_var, "predictive": predictive_var}


def check_window(window_s: float | None) -> None:
    """Refuse a fusion window that is not positive seconds (None: no window)."""
    if window_s is not None and not window_s > 0:
        raise ValueError(f"the fusion window must be positive seconds or None, got {window_s}")


@dataclass(frozen=True)
class Fused:
    """The fused control for the current place.

    control: curvature (1/m); variance: that of the fused estimate under the chosen mode
    (1 / sum(lambda) for evidential and evidential-aged, mean Var / n for uniform, Var of x_0 for
    none; NaN without variances); n: how many predictions were fused; age_m: how far back (m) the
    fused predictions were made, their weighted mean distance (0 for none): how much the fusion
    lags the car.
    For a lead between two bins, control, variance and age are interpolated between them and n is
    the nearer one's.
    """

    control: float
    variance: float
    n: int
    age_m: float = 0.0


class EvidentialFusion:
    """The buffer of past predictions keyed by distance bin, and the fusion over it."""

    def __init__(self, lookaheads: int, spacing: float = 1.0, mode: FusionMode = "evidential",
                 variance: VarianceKind = "epistemic", min_variance: float = 1e-12,
                 window_s: float | None = None, process_noise: float = DEFAULT_PROCESS_NOISE) -> None:
        if lookaheads < 1 or not spacing > 0:
            raise ValueError(f"need lookaheads >= 1 and spacing > 0, got {lookaheads}, {spacing}")
        check_window(window_s)
        if mode not in FUSION_MODES:
            raise ValueError(f"unknown fusion mode {mode!r}; choose from {FUSION_MODES}")
        if not (math.isfinite(process_noise) and process_noise >= 0):
            raise ValueError(f"the process noise must be finite and >= 0 (1/m)^2 per m, got {process_noise}")
        if variance not in _VARIANCES:
            raise ValueError(f"unknown variance {variance!r}; choose from {sorted(_VARIANCES)}")
        self.lookaheads = lookaheads
        self.spacing = spacing
        self.mode = mode
        self.variance = variance
        self.min_variance = min_variance  # keeps lambda finite for a (numerically) certain head
        self.window_s = window_s
        self.process_noise = process_noise  # used by "evidential-aged" only
        self.reset()

    def reset(self) -> None:
        """Forget all predictions (start-up, or after the safety driver took over)."""
        self._store: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}  # bin: (x, var, time)
        self._last_bin: int | None = None

    def bin_of(self, d: float) -> int:
        """The distance bin of travelled distance d (metres)."""
        return math.floor(d / self.spacing + 0.5)

    def update(self, d: float, x: np.ndarray, nig: tuple[np.ndarray, ...] | None = None,
               evidence: bool = True, ahead: float = 0.0, t: float | None = None) -> Fused:
        """Store this frame's predictions at distance d and return the fused control for the place
        `ahead` metres on (0: for d itself; at most the last lookahead). t: the frame's time (s),
        needed with a window.

        x: the K controls; nig: (gamma, nu, alpha, beta), each of K values, or None for a
        deterministic policy (then only "none" and "uniform" apply). evidence=False marks a
        frame that brings no new information (a repeated scan): its predictions are stored with
        infinite variance, so evidential fusion gives them no weight while any other member has
        some, and they never replace a prediction already in their bin (not the paper's).
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.lookaheads,):
            raise ValueError(f"expected {self.lookaheads} controls, got shape {x.shape}")
        if not np.isfinite(x).all() or not math.isfinite(d):
            raise ValueError("non-finite control or distance")
        if self.window_s is not None and (t is None or not math.isfinite(t)):
            raise ValueError(f"a fusion window needs each frame's time t, got {t}")
        if not 0.0 <= ahead <= (self.lookaheads - 1) * self.spacing:
            raise ValueError(f"ahead must be within the lookaheads, 0 to {(self.lookaheads - 1) * self.spacing} m, got {ahead}")
        if nig is None:
            if self.mode in WEIGHTED_MODES:
                raise ValueError(f"{self.mode} fusion needs the NIG outputs")
            var = np.full(self.lookaheads, np.nan)
        else:
            _, nu, alpha, beta = (np.asarray(a, dtype=np.float64) for a in nig)
            if not nu.shape == alpha.shape == beta.shape == x.shape:
                raise ValueError("NIG parameters must have one value per lookahead")
            with np.errstate(divide="ignore", invalid="ignore"):
                var = _VARIANCES[self.variance](nu, alpha, beta)
            if np.isnan(var).any() or (var < 0).any():
                raise ValueError("NIG parameters give no valid variance (need nu, beta > 0, alpha > 1)")
            if not evidence:
                var = np.full(self.lookaheads, np.inf)
        b = self.bin_of(d)
        if self._last_bin is not None and b < self._last_bin:
            raise ValueError(f"travelled distance went back (bin {b} after {self._last_bin})")
        self._last_bin = b
        if evidence or b not in self._store:
            self._store[b] = (x, var, math.nan if t is None else t)  # the latest frame in a bin stands for it
        for old in [k for k in self._store if k <= b - self.lookaheads]:
            del self._store[old]
        # bins beyond b hold nothing yet, so X(b + a) starts at x_a(b)
        a, f = divmod(ahead / self.spacing, 1.0)
        near = self._fuse(b + int(a), b, t)
        if f < 1e-9:
            return near
        far = self._fuse(b + int(a) + 1, b, t)
        return Fused((1.0 - f) * near.control + f * far.control, (1.0 - f) * near.variance + f * far.variance,
                     near.n if f < 0.5 else far.n, (1.0 - f) * near.age_m + f * far.age_m)

    def candidates(self, b: int, t: float | None = None,
                   now: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """X(b), the variances of its members and their lookaheads k, ordered by k; with a window,
        only the members predicted within window_s of time t, and always that of the current bin `now`."""
        xs, vs, ks = [], [], []
        for k in range(self.lookaheads):
            entry = self._store.get(b - k)
            if entry is None:
                continue
            if self.window_s is not None and b - k != now and t - entry[2] > self.window_s + 1e-9:
                continue  # predicted before the window
            xs.append(entry[0][k])
            vs.append(entry[1][k])
            ks.append(k)
        return np.array(xs), np.array(vs), np.array(ks)

    def _fuse(self, b: int, now: int, t: float | None) -> Fused:
        """Fuse X(b) at the current bin `now` (b > now when commanding ahead) and time t."""
        xs, vs, ks = self.candidates(b, t, now)
        ages = (now - (b - ks)) * self.spacing  # the member for lookahead k was predicted in bin b - k
        if self.mode == "none":
            return Fused(float(xs[0]), float(vs[0]), 1, float(ages[0]))
        if self.mode == "uniform":
            return Fused(float(xs.mean()), float(vs.mean() / len(xs)), len(xs), float(ages.mean()))
        vs = np.maximum(vs, self.min_variance)
        if self.mode == "evidential-aged":
            vs = vs + self.process_noise * ages  # the predict step: staler, less sure
        lam = 1.0 / vs  # an infinite variance gives lambda = 0
        total = lam.sum()
        if not total > 0:  # every member infinitely unsure: no preference among them
            return Fused(float(xs.mean()), math.inf, len(xs), float(ages.mean()))
        return Fused(float((lam * xs).sum() / total), float(1.0 / total), len(xs), float((lam * ages).sum() / total))
