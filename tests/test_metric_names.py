"""The metrics' names (``tmcl.metric_names``): spelled out here once more, on purpose. They are what every
run in every store is logged under and what the dashboards read, so a change to any of them must be a
decision (and a ``RENAMED`` entry), never a side effect of an edit."""

from __future__ import annotations

import re
from pathlib import Path

from tmcl import metric_names as n

ROOT = Path(__file__).resolve().parents[1]


def test_the_names_stay_what_runs_were_logged_under():
    assert (n.TEST_RETURN, n.TRAIN_RETURN, n.NORMALIZED_RETURN, n.EVAL_TRAIN_RETURN) == (
        "test/return", "train/return", "test/normalized_return", "eval_train/return")
    assert (n.RANDOM_RETURN, n.TRUE_DYNAMICS_RETURN) == ("ref/random_return", "ref/true_dynamics_return")
    assert (n.ASSIGNMENT_NMI, n.ASSIGNMENT_NMI_MAX, n.ASSIGNMENT_NMI_RATIO, n.ASSIGNMENT_PURITY) == (
        "model/assignment_nmi", "model/assignment_nmi_max", "model/assignment_nmi_ratio", "model/assignment_purity")
    assert (n.PLAN_MS_PER_ACTION, n.WORKER_RESTARTS, n.TEST_EXPLORE_STEPS) == (
        "plan/ms_per_action", "worker/restarts", "test/explore_steps")
    assert [n.seconds(p) for p in n.ITERATION_PHASES] == [
        "time/collect_s", "time/fit_s", "time/evaluate_s", "time/model_error_s", "time/scores_s", "time/checkpoint_s",
        "time/log_s"]
    assert (n.ITERATION_S, n.SETUP_S, n.REFERENCES_S, n.FINISH_S) == (
        "time/iteration_s", "time/setup_s", "time/references_s", "time/finish_s")
    assert n.group(2, "return") == "test/group2/return" and n.ref(1, "random_return") == "ref/group1/random_return"
    assert n.model("loss") == "model/loss"
    assert n.model_error(10) == "test/model_error_10"
    assert n.model_error(1, n.group(0, ""), n.REFERENCE, median=True) == "test/group0/reference/model_error_1_median"
    assert n.model_error(5, n.EVAL_TRAIN, n.RANDOM) == "eval_train/random/model_error_5"


def test_the_patterns_read_what_the_names_write():
    for kind in n.ERROR_KINDS:
        for median in (False, True):
            name = n.model_error(10, n.group(3, ""), kind, median)
            m = re.match(n.model_error_pattern(kind=kind, median=median, groups=True), name)
            assert m and m.group(1) == "10", name
            assert re.match(n.model_error_pattern(kind=kind, median=None, groups=True), name)
    assert not re.match(n.model_error_pattern(), "test/model_error_1_median")
    assert re.match(n.group_pattern("return"), n.group(4, "return")).group(1) == "4"
    assert re.match(n.ref_group_pattern(), n.ref(2, "true_dynamics_return")).groups() == ("2", "true_dynamics_return")


def test_older_runs_names_map_to_todays():
    assert n.current_name("test/random_return") == n.RANDOM_RETURN
    assert n.current_name("train/model_error_5") == "eval_train/model_error_5"
    assert n.current_names({"test/random_return": 1.0, n.RANDOM_RETURN: 2.0}) == {n.RANDOM_RETURN: 2.0}


def test_the_code_spells_no_metric_name_outside_the_names_module():
    """Outside ``tmcl/metric_names.py``, no string literal of the code (not the tests) starts with a metric
    namespace; the exceptions are file paths inside an MLflow model (``model/model.pt``)."""
    pattern = re.compile(r"""["'](?:test|train|model|plan|time|worker|eval_train|ref)/""")
    found = []
    for folder in ("platform", "workers", "sweeps", "dashboards", "tmcl_cli", "bench"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path.name == "metric_names.py":
                continue
            for i, line in enumerate(path.read_text().splitlines(), 1):
                code = line.split("#", 1)[0]
                if pattern.search(code) and '"model/model.pt"' not in code and '("model/...")' not in line:
                    found.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not found, "\n".join(found)


def test_the_names_module_imports_only_the_standard_library():
    import ast

    tree = ast.parse((ROOT / "platform" / "tmcl" / "metric_names.py").read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported <= {"__future__", "typing", "re"}, imported
