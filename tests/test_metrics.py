import math

import numpy as np
import pytest

from lidarnav.eval import metrics


def test_intervention_rule_on_hand_made_samples():
    offset = np.array([0.0, 0.99, -1.01, 0.2, 0.0, 0.0])
    heading = np.array([0.0, 0.0, 0.0, math.pi / 10 + 0.01, -math.pi / 10 + 0.01, 2 * math.pi + 0.4])
    assert metrics.needs_intervention(offset, heading).tolist() == [False, False, True, True, False, True]
    assert metrics.wrap_angle(2 * math.pi + 0.4) == pytest.approx(0.4)


def test_per_km_offsets_and_smoothness():
    assert metrics.interventions_per_km(3, 1500.0) == pytest.approx(2.0)
    assert math.isnan(metrics.interventions_per_km(0, 0.0))
    with pytest.raises(ValueError):
        metrics.interventions_per_km(-1, 10.0)
    assert metrics.offset_stats(np.array([0.5, -1.5, 1.0])) == pytest.approx((1.0, 1.5))
    k = np.array([0.0, 0.01, 0.03, 0.0])  # changes 0.01, 0.02, -0.03
    assert metrics.curvature_smoothness(k) == pytest.approx(math.sqrt((1e-4 + 4e-4 + 9e-4) / 3))
    assert metrics.curvature_smoothness(k, np.array([True, False, True])) == pytest.approx(math.sqrt(5e-4))
    with pytest.raises(ValueError):
        metrics.curvature_smoothness(k, np.array([True]))


def test_recovery_needs_a_held_stable_stretch_in_time():
    t = np.arange(0, 12.05, 0.1)
    offset = np.where(t < 3.0, 1.5, 0.1)  # stable from t = 3 s on
    heading = np.zeros_like(t)
    assert metrics.recovery_time(t, offset, heading) == pytest.approx(3.0)
    assert metrics.recovery_success(t, offset, heading, intervened=False)
    assert not metrics.recovery_success(t, offset, heading, intervened=True)
    late = np.where(t < 10.5, 1.5, 0.1)  # stable only from 10.5 s: too late
    assert not metrics.recovery_success(t, late, heading, intervened=False)
    short = offset.copy()
    short[(t > 4.0) & (t < 4.5)] = 0.8  # broken before 2 s were held: the clock restarts at 4.5 s
    assert metrics.recovery_time(t, short, heading) == pytest.approx(4.5)
    assert math.isnan(metrics.recovery_time(t, np.where(t < 11.0, 1.0, 0.0), heading))  # hold cut off


def test_maneuvers_junctions_and_spread():
    assert [metrics.maneuver_of(a) for a in (1.2, -1.2, 0.1)] == ["left", "right", "straight"]
    ok = metrics.junction_success([50.0, 120.0, 300.0], [65.0, 141.0])
    assert ok.tolist() == [False, True, True]
    assert metrics.junction_success([10.0], []).tolist() == [True]
    mean, std, n = metrics.mean_spread([1.0, 3.0, math.nan])
    assert (mean, n) == (2.0, 2) and std == pytest.approx(math.sqrt(2.0))
    assert metrics.mean_spread([])[2] == 0


@pytest.mark.parametrize("k, n", [(0, 1), (1, 1), (0, 5), (5, 5), (1, 3), (2, 7), (0, 40), (39, 40), (50, 100),
                                  (126, 136)])
def test_wilson_interval_matches_scipy(k, n):
    stats = pytest.importorskip("scipy.stats")
    for confidence in (0.95, 0.8):
        ci = stats.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
        lo, hi = metrics.wilson_interval(k, n, confidence)
        assert (lo, hi) == pytest.approx((ci.low, ci.high), abs=1e-12)
        assert 0.0 <= lo <= k / n <= hi <= 1.0 and hi > lo
    assert metrics.wilson_interval(0, n)[0] == 0.0 and metrics.wilson_interval(n, n)[1] == 1.0  # exact ends


def test_wilson_interval_edges():
    assert all(math.isnan(x) for x in metrics.wilson_interval(0, 0))
    for bad in ((-1, 5), (6, 5), (1, 0)):
        with pytest.raises(ValueError, match="successes"):
            metrics.wilson_interval(*bad)
    with pytest.raises(ValueError, match="confidence"):
        metrics.wilson_interval(1, 2, confidence=1.0)
    narrow, wide = metrics.wilson_interval(8, 10, 0.8), metrics.wilson_interval(8, 10, 0.99)
    assert wide[0] < narrow[0] and narrow[1] < wide[1]


def _bootstrap_by_loop(counts, distances, confidence=0.95, resamples=2000, seed=0):
    """The bootstrap of interventions per km written out as a plain loop over the documented draw."""
    n = len(counts)
    rates = []
    for row in np.random.default_rng(seed).integers(0, n, (resamples, n)):
        count = sum(counts[i] for i in row)
        distance = sum(distances[i] for i in row)
        if distance > 0:
            rates.append(1000.0 * count / distance)
    tail = 100.0 * (1.0 - confidence) / 2.0
    return tuple(np.percentile(rates, [tail, 100.0 - tail]))


def test_bootstrap_rate_interval_is_the_documented_resampling_of_episodes():
    counts = [0, 2, 1, 0, 5, 1, 0, 3]
    distances = [500.0, 480.0, 510.0, 300.0, 520.0, 0.0, 450.0, 505.0]  # one episode without distance
    for kwargs in ({}, {"seed": 7}, {"confidence": 0.8, "resamples": 300}):
        assert metrics.bootstrap_rate_interval(counts, distances, **kwargs) == pytest.approx(
            _bootstrap_by_loop(counts, distances, **kwargs), rel=1e-12)
    assert metrics.bootstrap_rate_interval(counts, distances, seed=1) != metrics.bootstrap_rate_interval(counts, distances)
    # all but one resample of [an episode without distance, one with] still have distance
    assert metrics.bootstrap_rate_interval([1, 1], [0.0, 1000.0], resamples=50) == pytest.approx(
        _bootstrap_by_loop([1, 1], [0.0, 1000.0], resamples=50))


def test_bootstrap_rate_interval_brackets_the_pooled_rate_and_narrows_with_more_episodes():
    counts = [0, 2, 1, 0, 5, 1, 0, 3]
    distances = [500.0, 480.0, 510.0, 300.0, 520.0, 490.0, 450.0, 505.0]
    pooled = metrics.interventions_per_km(sum(counts), sum(distances))
    lo, hi = metrics.bootstrap_rate_interval(counts, distances)
    assert lo < pooled < hi
    lo4, hi4 = metrics.bootstrap_rate_interval(counts * 4, distances * 4)
    assert lo4 < pooled < hi4 and hi4 - lo4 < 0.7 * (hi - lo)  # about half the width with 4x the episodes
    # every episode at 2 per km: every resample pools to 2 per km
    assert metrics.bootstrap_rate_interval([1, 2, 3, 0], [500.0, 1000.0, 1500.0, 0.0]) == (2.0, 2.0)
    for empty in (([], []), ([0, 1], [0.0, 0.0])):
        assert all(math.isnan(x) for x in metrics.bootstrap_rate_interval(*empty))
    with pytest.raises(ValueError):
        metrics.bootstrap_rate_interval([1, 2], [100.0])
    with pytest.raises(ValueError):
        metrics.bootstrap_rate_interval([-1], [100.0])


def test_failure_tags_name_the_length_when_it_is_not_the_default():
    from lidarnav.eval.scenarios import failure_tag, lane_scenarios
    from lidarnav.sim.faults import FaultConfig

    assert failure_tag(None) == "none" and failure_tag(FaultConfig()) == "every50m"
    assert failure_tag(FaultConfig(frames=10)) == "every50m-10f"
    long = next(lane_scenarios(1, FaultConfig(frames=10)))
    assert long.loop.faults.frames == 10 and "every50m-10f" in long.name
    assert failure_tag(FaultConfig(kinds=("blackout",), frames=10)) == "every50m-10f-blackout"
    assert failure_tag(FaultConfig(kinds=("sector", "noise"))) == "every50m-noise+sector"  # a set, in one order
    assert failure_tag(FaultConfig(kinds=("sector", "noise", "frozen", "blackout"))) == "every50m"


def test_drive_seeds_take_a_count_or_a_range_that_goes_on_from_an_earlier_run():
    from lidarnav.cli import build_parser
    from lidarnav.eval.scenarios import suite_scenarios

    def seeds(text):
        return build_parser().parse_args(["drive", "--checkpoint", "x.pt", "--seeds", text]).seeds

    assert [s.seed for s in suite_scenarios("intersections", seeds("3"), None)] == [0, 1, 2]
    later = suite_scenarios("intersections", seeds("16-18"), None)
    assert [s.seed for s in later] == [16, 17, 18] and later[0].name == "intersections-seed16"
    assert {s.seed for s in suite_scenarios("recovery", seeds("4-5"), None)} == {4, 5}
    assert [s.town for s in suite_scenarios("lane", seeds("4-5"), None)] == ["dev-1", "dev-2"]  # as seeds 4, 5 of 6
    for bad in ("0", "5-3", "-2", "a-b", "2-"):
        with pytest.raises(SystemExit):
            seeds(bad)


def test_turn_in_is_where_the_command_first_reaches_the_threshold_into_the_turn():
    s = np.arange(0.0, 100.0, 0.5)
    k = np.clip((s - 40.0) * 0.01, 0.0, 0.1)  # turns left from 40 m, reaches 0.05 1/m at 45 m
    left, right = math.radians(120), -math.radians(120)
    assert metrics.turn_in(s, k, 55.0, left) == pytest.approx(10.0)
    assert metrics.turn_in(s, -k, 55.0, right) == pytest.approx(10.0)
    assert math.isnan(metrics.turn_in(s, k, 55.0, right))  # never into a right turn
    assert metrics.turn_in(s, k, 40.0, left) == pytest.approx(-5.0)  # past the node
    assert metrics.turn_in(s, k, 55.0, left, since=50.0) == pytest.approx(5.0)  # not before the previous junction
    assert metrics.turn_in(s, k, 90.0, left) == pytest.approx(20.0)  # searched from `reach` m before the node
    assert math.isnan(metrics.turn_in(s, k, 55.0, left, threshold=0.2))


def test_turned_is_the_heading_an_arc_turns_through():
    s = np.arange(0.0, 100.0, 0.5)
    k = np.where((s >= 40.0) & (s <= 60.0), 0.1, 0.0)  # a 10 m radius arc over 20 m: 2 rad
    assert metrics.turned(s, k, 30.0, 70.0) == pytest.approx(2.0 + 2 * 0.5 * 0.5 * 0.1)  # + the steps' half-sample ramps
    assert metrics.turned(s, k, 45.0, 55.0) == pytest.approx(1.0)  # inside the arc: exact
    assert metrics.turned(s, -k, 45.0, 55.0) == pytest.approx(-1.0)  # right is negative
    radius, arc = 7.0, math.radians(146)  # node 11's right turn at a constant radius, sampled unevenly
    t = np.sort(np.random.default_rng(0).uniform(0.0, radius * arc, 400))
    assert metrics.turned(t, np.full_like(t, -1 / radius), t[0], t[-1]) == pytest.approx(-(t[-1] - t[0]) / radius)
    assert math.isnan(metrics.turned(s, k, 10.2, 10.4))  # no two samples
    assert math.isnan(metrics.turned(s, np.full_like(s, np.nan), 0.0, 50.0))  # the reference has no policy


def test_turn_in_table_compares_the_policy_beside_the_expert_per_corner():
    from lidarnav.eval.report import turn_in_table

    def record(policy_m, policy_deg, shadow=True, controller="p (beside the expert)"):
        corners = [{"node": 4, "maneuver": "left", "success": True, "turn_in_m": 10.0, "policy_turn_in_m": policy_m,
                    "turned_deg": 120.0, "policy_turned_deg": policy_deg},
                   {"node": 9, "maneuver": "right", "success": True, "turn_in_m": 8.0, "policy_turn_in_m": 8.0,
                    "turned_deg": -110.0, "policy_turned_deg": -100.0},
                   {"node": 5, "maneuver": "straight", "success": True, "turn_in_m": None, "policy_turn_in_m": None,
                    "turned_deg": 1.0, "policy_turned_deg": 2.0}]
        return {"suite": "intersections", "controller": controller, "shadow": shadow, "junctions": corners}

    table = turn_in_table([record(12.0, 126.0), record(11.0, 124.0), record(None, 122.0),
                           record(3.0, 0.0, False, "p")])
    rows = [line for line in table.splitlines() if line.startswith("| p")]
    assert rows == ["| p (beside the expert) | 4 | left | 3 | 10.0 ± 0.0 | 11.5 ± 0.7 | 1.5 ± 0.7 | 4.0 ± 2.0 |",
                    "| p (beside the expert) | 9 | right | 3 | 8.0 ± 0.0 | 8.0 ± 0.0 | 0.0 ± 0.0 | -10.0 ± 0.0 |"]
    old = record(12.0, 126.0)  # drives recorded before the passages' turned degrees
    old["junctions"] = [{k: v for k, v in j.items() if "turned" not in k} for j in old["junctions"]]
    assert turn_in_table([old]).splitlines()[-2].endswith("| 2.0 ± 0.0 | n/a |")


def test_suite_tables_print_every_suite_driven_and_the_turn_ins_of_shadow_runs():
    from lidarnav.eval.report import NOTATION, suite_tables

    corner = {"node": 4, "maneuver": "left", "success": False, "turn_in_m": 10.0, "policy_turn_in_m": 12.0,
              "turned_deg": 120.0, "policy_turned_deg": 126.0}
    tour = {"suite": "intersections", "controller": "p", "shadow": False, "junctions": [corner]}
    only = suite_tables([tour])
    assert "Success per maneuver" in only and "| p | 0.00 [0.00, 0.79] (0/1) | 0.00 [0.00, 0.79] (0/1) |" in only
    assert only.endswith(NOTATION) and "all towns" not in only
    assert "Success per node" in only and "tighter (deg)" not in only
    assert "| p | 4 left 1 / 1 |" in only
    passed = dict(corner, success=True)
    lost = suite_tables([dict(tour, junctions=[corner, passed, dict(passed, node=9, maneuver="right"),
                                               dict(corner, node=2, maneuver="straight")]),
                         dict(tour, controller="q", junctions=[passed])])
    assert "| p | 2 straight 1 / 1, 4 left 1 / 2 |" in lost and "| q | none |" in lost
    assert "tighter (deg)" in suite_tables([tour, dict(tour, controller="p (beside the expert)", shadow=True)])


def _lane_record(controller, interventions, distance_m, offset=0.3):
    return {"suite": "lane", "controller": controller, "failures": "none", "interventions": [[0.0]] * interventions,
            "metrics": {"distance_m": distance_m, "interventions_per_km": 1000.0 * interventions / distance_m,
                        "mean_offset_m": offset, "max_offset_m": 2 * offset, "smoothness": 1e-3,
                        "realtime_factor": 2.0, "latency_ms_median": 10.0}}


def test_report_tables_give_rates_with_wilson_intervals_and_counts_and_pooled_per_km_with_bootstrap():
    from lidarnav.eval.report import NOTATION, suite_tables

    lane = [_lane_record("p", 1, 500.0), _lane_record("p", 0, 500.0), _lane_record("p", 3, 1000.0),
            _lane_record("q", 0, 2000.0)]
    # 126 of 136 recovery trials: 66 / 68 at 10 deg, 60 / 68 at 20 deg
    recovery = [{"suite": "recovery", "controller": "p", "direction": "ccw", "seed": i % 4, "angle_deg": angle,
                 "recovery": {"success": i < ok, "time_s": 3.0 if i < ok else math.nan}}
                for angle, ok in ((10.0, 66), (20.0, 60)) for i in range(68)]
    text = suite_tables(lane + recovery)
    lo, hi = metrics.bootstrap_rate_interval([1, 0, 3], [500.0, 500.0, 1000.0])
    assert lo < 2.0 < hi
    assert f"| p | none | 3 | 2.00 | 2.0 [{lo:.1f}, {hi:.1f}] | 0.30 ± 0.00 |" in text  # 4 in 2 km, pooled
    assert "| q | none | 1 | 2.00 | 0.0 [0.0, 0.0] |" in text
    assert "| controller | direction | trials | success rate | time to stable (s) | 10 deg | 20 deg |" in text
    assert ("| p | ccw | 136 | 0.93 [0.87, 0.96] (126/136) | 3.0 ± 0.0 | 0.97 [0.90, 0.99] (66/68) "
            "| 0.88 [0.78, 0.94] (60/68) |") in text
    assert "per-seed" not in text and text.count(NOTATION) == 2


def test_intersections_of_several_towns_are_shown_over_all_towns_then_per_town():
    from lidarnav.eval.report import intersection_tables

    def tour(controller, town, passes):
        return {"suite": "intersections", "controller": controller, "town": town, "shadow": False,
                "junctions": [{"node": node, "maneuver": maneuver, "success": ok} for node, maneuver, ok in passes]}

    results = [tour("p", "test-3", [(4, "left", True), (4, "left", False), (7, "right", True)]),
               tour("p", "monaco", [(4, "straight", True), (9, "left", True)]),
               tour("q", "monaco", [(4, "straight", False)])]
    text = intersection_tables(results)
    sections = text.split("\n\n")
    assert sections[0].startswith("Success per maneuver, all towns")
    assert ("| p | 0.80 [0.38, 0.96] (4/5) | 0.67 [0.21, 0.94] (2/3) | 1.00 [0.21, 1.00] (1/1) "
            "| 1.00 [0.21, 1.00] (1/1) |") in text  # all, left, right, straight
    assert "| controller | monaco | test-3 |" in text
    assert "| p | 1.00 [0.34, 1.00] (2/2) | 0.67 [0.21, 0.94] (2/3) |" in text
    assert "| q | 0.00 [0.00, 0.79] (0/1) | - |" in text
    # node 4 is another intersection in each town
    monaco = text[text.index("Success per node, town monaco"):text.index("Success per node, town test-3")]
    assert "| p | 1.00 [0.34, 1.00] (2/2) | 1.00 [0.21, 1.00] (1/1) | 1.00 [0.21, 1.00] (1/1) |" in monaco
    assert "| q | 0.00 [0.00, 0.79] (0/1) | 0.00 [0.00, 0.79] (0/1) | - |" in monaco and "| q | 4 straight 1 / 1 |" in monaco
    test3 = text[text.index("Success per node, town test-3"):]
    assert "| controller | all | 4 | 7 |" in test3 and "| p | 4 left 1 / 2 |" in test3 and "| q |" not in test3
    one = intersection_tables(results[:1])
    assert "all towns" not in one and "Success per town" not in one and "| p | 4 left 1 / 2 |" in one


def test_checkpoints_of_the_same_file_name_get_names_that_tell_them_apart():
    from lidarnav.eval.commands import checkpoint_names

    assert checkpoint_names(["runs/a/best.pt", "runs/b/best.pt", "checkpoints/nav.pt"]) == ["a/best", "b/best", "nav"]
    assert checkpoint_names(["x/runs/best.pt", "y/runs/best.pt"]) == ["x/runs/best", "y/runs/best"]
    assert checkpoint_names(["best.pt", "a/best.pt"]) == ["best", "a/best"]
    assert checkpoint_names(["a/best.pt", "a/best.pt"]) == ["best", "best"]  # the same file twice
