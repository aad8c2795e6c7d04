"""The report's head-selection tables (dashboards/selection.py), on tables shaped as a run logs them."""

from __future__ import annotations

import pandas as pd
import pytest

from dashboards import selection
from tmcl import metric_names as names
from workers.runtime.metrics import head_selection

ASSIGNMENT = {"params": [0.25, 2.5], "table": [[[0.1, 0.0, 0.9], [0.8, 0.2, 0.0]], [[0.7, 0.3, 0.0], [0.0, 0.0, 1.0]]]}
GROUPS = [{"group": 0, "params": [0.1], "counts": [[[0, 0, 10], [10, 0, 0]]]},
          {"group": 1, "params": [2.75, 3.0], "counts": [[[4, 6, 0], [5, 0, 5]], [[0, 10, 0], [0, 0, 10]]]}]


def test_a_groups_table_gives_each_members_shares_and_the_nearest_training_parameters_head():
    logged, metrics = head_selection(GROUPS, ASSIGNMENT)
    t = selection.group_table(logged, 1)
    # member 0: heads 0, 1 over both masses = 4, 16, 0 of 20; 2.5's head in member 0 is 0
    assert t.loc[0, ["head0", "head1", "head2"]].tolist() == [0.2, 0.8, 0.0]
    assert (t.loc[0, "nearest training"], t.loc[0, "its head"], t.loc[0, "on its head"]) == ("2.5", "0", 0.2)
    assert (t.loc[1, "its head"], t.loc[1, "on its head"]) == ("2", 0.75)
    # the table's steps on the assigned head agree with the logged metric
    share = (t["on its head"] * 20).sum() / 40
    assert share == pytest.approx(metrics[names.group(1, names.SELECTION_NEAREST)])
    assert list(selection.tables(logged)) == [0, 1]


def test_the_summary_is_over_seeds_of_the_final_value_or_of_a_window():
    key = names.group(0, names.SELECTION_NEAREST)
    history = pd.DataFrame({"run_id": ["a", "a", "a", "b", "b", "b"], "iteration": [7, 8, 9] * 2,
                            key: [0.2, 0.4, 0.6, 0.4, 0.6, 0.8]})
    runs = pd.DataFrame({"run_id": ["a", "b"], "env": ["halfcheetah"] * 2, "variant": ["tmcl"] * 2, "seed": [0, 1]})
    final = selection.summary(runs, history).iloc[0]
    assert (final["mean"], final["std"], final["seeds"]) == (pytest.approx(0.7), pytest.approx(0.1414, abs=1e-4), 2)
    window = selection.summary(runs, history, (7, 9)).iloc[0]
    assert window["mean"] == pytest.approx(0.5)  # runs' means 0.4 and 0.6
    assert selection.summary(runs, history, (6, 9)).empty  # no run has iteration 6: none covers the window
    assert selection.summary(runs, history.drop(columns=[key])).empty
    # a one-head run has no choice to read (runs from before collect left it out logged a trivial 1)
    one_head = runs.assign(**{"model.num_heads": [3, 1]})
    assert selection.summary(one_head, history).iloc[0]["seeds"] == 1
