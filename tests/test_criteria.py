"""A study's criteria file, read by `tmcl report --criteria` (dashboards/criteria.py): what it accepts, and the
verdicts it reads from a history, by arithmetic a reader can redo."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd
import pytest

from dashboards import criteria as crit
from tmcl import metric_names as names
from tmcl.sweeps import SWEEPS

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "docs" / "results" / "halfcheetah-attribution" / "criteria.yaml"


def history(values: dict[str, list[float]], metric: str = names.TEST_RETURN, iterations=(7, 8, 9)) -> pd.DataFrame:
    """Runs of methods on seeds: values[method][seed] is the run's value at every iteration (+ iteration / 10)."""
    rows = []
    for method, per_seed in values.items():
        for seed, v in enumerate(per_seed):
            for it in iterations:
                rows.append({"run_id": f"{method}-{seed}", "env": "halfcheetah", "method": method, "variant": method,
                             "seed": seed, "iteration": it, "env_steps": 1600 * (it + 1), "run.iterations": 10,
                             "run.train_episodes": 8, metric: v + it / 10})
    return pd.DataFrame(rows)


def test_a_paired_check_reads_the_t_interval_of_the_per_seed_differences():
    # differences 2, 4, 6 (the iteration offsets cancel): mean 4, sample std 2, t(0.975, 2) = 4.303
    h = history({"tmcl": [12, 14, 16, 18], "pets": [10, 10, 10]})
    f = crit.parse({"iterations": "7-9", "criteria": [
        {"id": "d", "title": "ahead", "checks": [{"a": "tmcl", "b": "pets", "expect": "ahead"}]},
        {"id": "a", "title": "no gain", "checks": [{"a": "tmcl", "b": "pets", "expect": "no_gain"}]}]})
    t = crit.evaluate(f, h)
    r = t.iloc[0]
    assert (r.seeds, r.per_seed, r.n) == ("0,1,2", "2,4,6", 3)
    assert (r["mean"], r["std"]) == (pytest.approx(4.0), pytest.approx(2.0))
    assert r.ci_low == pytest.approx(4 - 4.302653 * 2 / 3 ** 0.5, abs=1e-5) and r.ci_low < 0  # [-0.97, 8.97]
    assert dict((i, v) for i, _, v in crit.summary(t)) == {"d": "not met", "a": "met"}


def test_lower_every_seed_above_and_mean_at_least_and_a_method_that_never_ran():
    h = pd.concat([history({"tmcl": [0.8, 0.7, 0.9], "mcl": [0.5, 0.6, 0.95]}, names.ASSIGNMENT_NMI_RATIO),
                   history({"tmcl": [0.5, 0.6, 0.55]}, names.group(1, names.SELECTION_NEAREST))])
    f = crit.parse({"criteria": [
        {"id": "e", "checks": [{"a": "mcl", "b": "tmcl", "metric": names.ASSIGNMENT_NMI_RATIO,
                                "expect": "lower_every_seed"}]},
        {"id": "h", "checks": [{"a": "tmcl", "metric": names.group(1, names.SELECTION_NEAREST), "expect": "above",
                                "value": 1 / 3}]},
        {"id": "i", "checks": [{"a": "tmcl", "metric": names.ASSIGNMENT_NMI_RATIO, "expect": "mean_at_least",
                                "value": 1.5}]},
        {"id": "f", "checks": [{"a": "tmcl", "b": "grbal", "expect": "ahead"}]},
        {"id": "pearl", "checks": [{"a": "tmcl", "b": "pearl", "expect": "report"}]}]})
    t = crit.evaluate(f, h)
    verdicts = dict((i, v) for i, _, v in crit.summary(t))
    # seed 2: MCL 0.95 + 0.9 against T-MCL's 0.9 + 0.9 (final iteration 9): not lower in every seed
    assert verdicts == {"e": "not met", "h": "met", "i": "not met", "f": "not met", "pearl": "report only"}
    assert t[t.criterion == "f"].iloc[0].why == "no runs to read"
    assert "**not met**" in crit.markdown(t) and "(no runs to read)" in crit.markdown(t)


def test_report_entries_pair_the_same_methods_on_other_metrics_without_a_verdict():
    f = crit.parse({"criteria": [{"id": "b", "checks": [{"a": "tmcl", "b": "x"}], "report": ["test/group0/return"]}]})
    (c,) = f.criteria
    assert [(k.metric, k.expect, k.verdict) for k in c.checks] == [
        (names.TEST_RETURN, "ahead", True), ("test/group0/return", "report", False)]


@pytest.mark.parametrize("doc, message", [
    ({"criteria": []}, "criteria must be a list"),
    ({"criteria": [{"id": "a", "checks": [{"a": "tmcl", "b": "pets", "expect": "better"}]}]},
     "expect 'better': a paired check takes one of ahead, no_gain"),
    ({"criteria": [{"id": "a", "checks": [{"a": "tmcl", "expect": "above"}]}]}, "needs a number `value`"),
    ({"criteria": [{"id": "a", "checks": [{"a": "tmcl", "b": "pets", "metrc": "x"}]}]}, "unknown keys metrc"),
    ({"criteria": [{"id": "a", "checks": [{"a": "t", "b": "p"}]}, {"id": "a", "checks": [{"a": "t", "b": "p"}]}]},
     "needs an id of its own"),
    ({"iterations": "9-7", "criteria": [{"id": "a", "checks": [{"a": "t", "b": "p"}]}]}, "end comes before its start"),
    ({"level": 95, "criteria": [{"id": "a", "checks": [{"a": "t", "b": "p"}]}]}, "between 0 and 1"),
])
def test_a_criteria_file_that_cannot_be_read_is_refused_naming_the_place(doc, message):
    with pytest.raises(crit.CriteriaError, match=re.escape(message)):
        crit.parse(doc, "criteria.yaml")


def test_the_attribution_studys_criteria_name_only_its_methods_and_metrics_a_run_logs():
    """A typo in the criteria fixed before the runs would make a criterion unreadable after them."""
    f = crit.load(STUDY)
    methods = {v.method for s in ("study-attribution", "study-attribution-baselines") for v in SWEEPS[s].variants}
    logged = [names.TEST_RETURN, names.ASSIGNMENT_NMI_RATIO, names.group_pattern("return"),
              names.group_pattern(names.SELECTION_NEAREST), names.model_error_pattern(kind=names.REFERENCE,
                                                                                       median=True, groups=True)]
    assert f.iterations == (7, 9) and f.level == 0.95
    assert [c.id for c in f.criteria] == ["a", "b", "c", "d", "e", "f", "g-a", "g-b", "g-c", "g-d", "g-e", "g-f",
                                          "h", "i", "pearl"]
    for c in f.criteria:
        for check in c.checks:
            assert {check.a, check.b} - {None} <= methods, (c.id, check)
            assert any(check.metric == p or re.match(p, check.metric) for p in logged), (c.id, check.metric)
