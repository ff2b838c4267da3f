"""The ranking of policies by the default off-policy estimate (cds.evaluate.ranking), by hand."""

import pytest

from cds.evaluate.ranking import RANKING, RULES, order_key, policy_ranks, ranks


def _result(point, lower_bound, support):
    return {"default": {"raw": point, "lower_bound": lower_bound}, "support": support}


# A and C are supported (support >= 0.1), B and D are withheld; D's lower bound (-0.9) lies above
# A's point estimate (-1.0), which is where "mixed" and "supported first" part
RESULTS = {"A": _result(-1.0, -1.4, 0.5), "B": _result(-0.5, -2.0, 0.05), "C": _result(-0.8, -1.1, 0.3),
           "D": _result(-0.7, -0.9, 0.02)}


@pytest.mark.parametrize("rule, expected", [
    ("point", {"B": 1, "D": 2, "C": 3, "A": 4}),
    ("lower bound", {"D": 1, "C": 2, "A": 3, "B": 4}),
    ("mixed", {"C": 1, "D": 2, "A": 3, "B": 4}),
    ("supported first", {"C": 1, "A": 2, "D": 3, "B": 4}),
])
def test_policy_ranks_by_hand(rule, expected):
    assert policy_ranks(RESULTS, 0.1, rule) == expected


def test_the_default_rule_is_mixed_and_ties_share_the_better_rank():
    assert RANKING == "mixed" and policy_ranks(RESULTS, 0.1) == policy_ranks(RESULTS, 0.1, "mixed")
    assert ranks({"a": (0.0, 1.0), "b": (0.0, 2.0), "c": (0.0, 1.0), "d": (0.0, 0.5)}) == {"b": 1, "a": 2, "c": 2, "d": 4}
    # the support threshold decides which number stands for a policy
    assert policy_ranks(RESULTS, 0.01, "mixed") == policy_ranks(RESULTS, 0.01, "point")


def test_no_lower_bound_falls_back_to_the_point_estimate():
    res = {"x": _result(-1.0, None, 0.05), "y": _result(-1.2, -1.3, 0.5)}
    assert policy_ranks(res, 0.1, "mixed") == {"x": 1, "y": 2}


def test_an_unknown_rule_names_the_valid_ones():
    with pytest.raises(ValueError, match="'best' is not one of: point, lower bound, mixed, supported first"):
        order_key(0.0, 0.0, True, "best")
    assert set(RULES) == {"point", "lower bound", "mixed", "supported first"}
