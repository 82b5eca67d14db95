"""The analytic optimum (Sec. IV-C): the paper's Table I/II numbers and small sets checked by hand."""

import json
from fractions import Fraction

import pytest

from hapticjax.optimal import (expected_glances, fixed_n_accuracy, format_summary, optimal_summary,
                               penalty, plot_n_opt_histogram, reward_optimal)
from hapticjax.world.objects import COMPOSITE_TABLE_I, composite_from_file, composite_set

T = COMPOSITE_TABLE_I


@pytest.fixture(scope="module")
def table_i():
    return expected_glances(T)


# ------------------------------------------------------------------------------- Table I / II

def test_expected_glances_table_i_is_33_over_13(table_i):
    assert table_i.expected_glances_exact == Fraction(33, 13)
    assert table_i.expected_glances == pytest.approx(2.538, abs=5e-4)


def test_first_location_matches_table_ii_t0(table_i):
    assert [round(v, 3) for v in table_i.first_location] == [2.846, 2.923, 3.077, 2.538]
    assert table_i.best_first_location == 3


def test_table_ii_t1_rows_match_paper(table_i):
    rows = table_i.table_ii
    assert rows[0]["step"] == 0 and rows[0]["count"] == 13 and rows[0]["best"] == 3
    t1 = [r for r in rows if r["step"] == 1]
    assert [r["knowledge"] for r in t1] == [[None, None, None, f] for f in (0, 1, 2, 4, 5)]
    assert [r["count"] for r in t1] == [1, 1, 2, 4, 5]
    assert [round(100 * r["prob"]) for r in t1] == [8, 8, 15, 31, 38]
    paper = [[0.00, 0.00, 0.00], [0.00, 0.00, 0.00], [2.00, 1.00, 2.00], [1.50, 2.00, 2.25],
             [2.40, 2.60, 2.40]]
    for row, want in zip(t1, paper):
        assert row["glance"][3] is None  # socket 3 already observed
        assert row["glance"][:3] == pytest.approx(want, abs=1e-9)
    # chosen next socket; the 2.40 tie at (-, -, -, 5) goes to the lowest index
    assert [r["best"] for r in t1] == [None, None, 1, 0, 0]


def test_per_object_n_opt_table_i(table_i):
    per = table_i.per_object
    assert per == [1, 3, 2, 3, 3, 4, 1, 3, 2, 2, 3, 4, 2]
    # paper: two objects identified in one glance, the maximum is four
    assert per.count(1) == 2 and max(per) == 4
    assert Fraction(sum(per), len(per)) == Fraction(33, 13)


def test_decision_tree_leaves_are_all_objects_at_their_depth(table_i):
    leaves = {}

    def walk(node, depth):
        if "object" in node:
            assert node["object"] not in leaves
            leaves[node["object"]] = depth
            return
        assert abs(sum(b["prob"] for b in node["branches"]) - 1.0) < 1e-12
        for b in node["branches"]:
            walk(b["child"], depth + 1)

    tree = table_i.decision_tree
    assert tree["socket"] == 3
    walk(tree, 0)
    assert [leaves[k] for k in range(13)] == table_i.per_object


def test_fixed_n_accuracy_table_i():
    assert [fixed_n_accuracy(T, n) for n in (1, 2, 3, 4)] == pytest.approx([5 / 13, 9 / 13, 12 / 13, 1.0])
    assert fixed_n_accuracy(T, 0) == pytest.approx(1 / 13)
    assert fixed_n_accuracy(T, 7) == 1.0


def test_object_set_input_and_file(tmp_path):
    assert expected_glances(composite_set()).expected_glances_exact == Fraction(33, 13)
    f = tmp_path / "mine.json"
    f.write_text(json.dumps([{"name": "a", "features": [0, 0, 0, 0]}, {"name": "b", "features": [0, 1, 0, 0]},
                             {"name": "c", "features": [0, 1, 0, 2]}]))
    res = expected_glances(composite_from_file(f))
    assert res.object_names == ("a", "b", "c")
    assert res.expected_glances_exact == Fraction(5, 3)


# ---------------------------------------------------------------------------- hand-checked sets

def test_two_objects_differing_in_one_socket():
    res = expected_glances([(1, 0, 2, 5), (1, 0, 4, 5)])  # the paper's Sec. IV-C example
    assert res.expected_glances == 1.0
    # an uninformative first glance costs one glance and leaves the one informative glance to do
    assert res.first_location == [2.0, 2.0, 1.0, 2.0]
    assert res.per_object == [1, 1]
    assert res.decision_tree["socket"] == 2


def test_three_objects_by_hand():
    # socket 0 splits {A, B} | {C}, socket 1 splits {A} | {B, C}: both 1 + 2/3 * 1 = 5/3
    res = expected_glances([(0, 0), (0, 1), (1, 1)])
    assert res.expected_glances_exact == Fraction(5, 3)
    assert res.first_location == pytest.approx([5 / 3, 5 / 3])
    assert res.best_first_location == 0  # tie -> lowest socket
    assert res.per_object == [2, 2, 1]
    assert fixed_n_accuracy([(0, 0), (0, 1), (1, 1)], 1) == pytest.approx(2 / 3)
    assert fixed_n_accuracy([(0, 0), (0, 1), (1, 1)], 2) == 1.0


def test_one_socket_separates_all():
    res = expected_glances([(0, 0, 0), (1, 0, 0), (2, 0, 0)])
    assert res.expected_glances == 1.0
    assert res.first_location == [1.0, 2.0, 2.0]
    assert res.per_object == [1, 1, 1]


def test_single_object_needs_no_glance():
    res = expected_glances([(3, 1, 4, 1)])
    assert res.expected_glances == 0.0 and res.per_object == [0]
    assert res.first_location == [0.0] * 4
    assert fixed_n_accuracy([(3, 1, 4, 1)], 0) == 1.0
    r = reward_optimal([(3, 1, 4, 1)], -0.05, 10)
    assert (r.expected_reward, r.expected_glances, r.accuracy) == (1.0, 0.0, 1.0)


def test_identical_objects_raise_naming_them():
    with pytest.raises(ValueError, match=r"objects 0 .* and 2 .*identical"):
        expected_glances([(1, 2, 3, 4), (1, 2, 3, 5), (1, 2, 3, 4)])
    with pytest.raises(ValueError, match="identical"):
        fixed_n_accuracy([(1, 1), (1, 1)], 1)
    with pytest.raises(ValueError, match="identical"):
        reward_optimal([(1, 1), (1, 1)], -0.1, 3)


# ------------------------------------------------------------------------------ reward optimum

def test_penalty_eq2():
    assert penalty(0.25, 10) == pytest.approx(-0.05)
    assert penalty(0.5, 4, r_correct=2.0) == pytest.approx(-0.5)
    with pytest.raises(ValueError):
        penalty(1.0, 10)


def test_reward_optimal_table_i_paper_value():
    r = reward_optimal(T, penalty(0.25, 10), 10)
    assert r.expected_reward == pytest.approx(1 - 0.05 * 33 / 13)
    assert round(r.expected_reward, 3) == 0.873
    assert r.expected_glances == pytest.approx(33 / 13) and r.accuracy == pytest.approx(1.0)


def test_reward_optimal_two_objects():
    two = [(0, 0), (0, 1)]
    # p = -0.9: one glance still pays (1 - 0.9 = 0.1 > 0 for a coin-flip guess)
    r = reward_optimal(two, -0.9, 10)
    assert r.expected_reward == pytest.approx(0.1) and r.expected_glances == 1.0 and r.accuracy == 1.0
    # p = -1.5 (admissible by Eq. 1 for n_max = 1): stop at once, uniform guess between 2 -> 0
    r = reward_optimal(two, -1.5, 1)
    assert r.expected_reward == pytest.approx(0.0) and r.stops_at_once
    assert r.expected_glances == 0.0 and r.accuracy == 0.5
    # p = -1: exact tie between stopping and glancing is resolved towards STOP
    r = reward_optimal(two, -1.0, 10)
    assert r.expected_reward == pytest.approx(0.0) and r.expected_glances == 0.0
    # n_max = 0: forced to guess
    assert reward_optimal(two, -0.01, 0).accuracy == 0.5


def test_reward_optimal_large_penalty_stops_early_with_lower_accuracy():
    full = 1 - 0.7 * 33 / 13
    at_once = 1 / 13 - 12 / 13
    r = reward_optimal(T, -0.7, 10)
    assert 0 < r.expected_glances < 33 / 13 and r.accuracy < 1.0
    assert r.expected_reward > max(full, at_once) + 1e-6  # strictly better than both simple policies


def test_reward_optimal_with_budget_reaches_fixed_n_accuracy():
    # with a negligible penalty and a budget of n glances the optimum maximises accuracy
    for n in (1, 2, 3, 4):
        r = reward_optimal(T, -1e-6, n)
        assert r.accuracy == pytest.approx(fixed_n_accuracy(T, n))


def test_reward_optimal_rejects_positive_penalty():
    with pytest.raises(ValueError):
        reward_optimal(T, 0.1, 10)


# ---------------------------------------------------------------------------- summary / report

def test_summary_is_json_and_complete():
    s = json.loads(json.dumps(optimal_summary(composite_set(), b=0.25, n_max=10)))
    assert s["expected_glances"] == pytest.approx(33 / 13)
    assert s["expected_glances_exact"] == "33/13"
    assert [round(v, 3) for v in s["first_location"]] == [2.846, 2.923, 3.077, 2.538]
    assert len(s["per_object"]) == 13
    assert s["fixed_n_accuracy"] == pytest.approx({"1": 5 / 13, "2": 9 / 13, "3": 12 / 13, "4": 1.0})
    assert s["penalty"] == pytest.approx(-0.05)
    assert s["expected_reward"] == pytest.approx(1 - 0.05 * 33 / 13)
    assert s["n_opt_histogram"] == {"1": 2, "2": 4, "3": 5, "4": 2}
    assert len(s["table_ii"]) == 6


def test_format_summary_shows_table():
    text = format_summary(optimal_summary(T))
    assert "33/13" in text and "*2.54" in text
    assert "(-, -, -, 5)" in text and "2.60" in text
    assert "N=2: 69.2%" in text and "0.8731" in text


def test_plot_writes_png(tmp_path):
    out = tmp_path / "fig5.png"
    plot_n_opt_histogram(optimal_summary(T), out)
    data = out.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"
