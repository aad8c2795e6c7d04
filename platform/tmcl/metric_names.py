"""The names of every metric a run logs, in one place: the driver logs them, and the CLI, the sweeps, the
dashboards, the benchmarks and the tests read them from here. No dependencies: any layer imports it.

Namespaces:

- ``train/``: the iteration's training episodes; ``eval_train/``: the fitted model on training
  parameters (``run.eval_train_episodes``);
- ``test/``: the unseen parameters, mean over the test groups, and ``test/group<g>/`` each group's own;
  ``test/reference/`` and ``test/group<g>/reference/``: the model errors on the reference episodes every
  method of a seed shares;
- ``model/``: the fit (its losses, the assignment's scores for a family with heads);
- ``plan/``, ``worker/``: planning speed, worker restarts;
- ``ref/``: the references (random actions, MPC with the exact dynamics), logged once at step 0;
- ``time/``: seconds per phase of an iteration, and of the run's set-up and finish.

The names never change: a dashboard reads old runs through ``current_name`` (the few renamed ones).
"""

from __future__ import annotations

from typing import Any

# ----- returns ---------------------------------------------------------------------------------------
TEST_RETURN = "test/return"  # the unseen-env return, mean over the test groups: the headline number
TRAIN_RETURN = "train/return"  # the iteration's training episodes
EVAL_TRAIN = "eval_train/"  # the fitted model on training parameters: <EVAL_TRAIN>return, its model errors
EVAL_TRAIN_RETURN = EVAL_TRAIN + "return"
NORMALIZED_RETURN = "test/normalized_return"  # 0 random actions, 1 MPC with the exact dynamics
TEST_EXPLORE_STEPS = "test/explore_steps"  # steps an exploring agent took before its scored episodes
TEST = "test/"

# ----- references, logged once ------------------------------------------------------------------------
REF = "ref/"
RANDOM_RETURN = "ref/random_return"  # uniformly random actions, mean over the test groups
TRUE_DYNAMICS_RETURN = "ref/true_dynamics_return"  # MPC with the exact dynamics, mean over the test groups

# ----- the fit ---------------------------------------------------------------------------------------
MODEL = "model/"
ASSIGNMENT_NMI = "model/assignment_nmi"  # how well the heads' windows follow the parameters (a family with heads)
ASSIGNMENT_PURITY = "model/assignment_purity"
ASSIGNMENT_NMI_MAX = "model/assignment_nmi_max"  # the most any assignment of these windows could reach
ASSIGNMENT_PURITY_MAX = "model/assignment_purity_max"
ASSIGNMENT_NMI_RATIO = "model/assignment_nmi_ratio"  # NMI / its maximum
ASSIGNMENT_PURITY_RATIO = "model/assignment_purity_ratio"

# the share of a test group's (member, planning step) pairs that planned with the head the nearest
# training parameter's windows went to: test/group<g>/<SELECTION_NEAREST> (a family with heads)
SELECTION_NEAREST = "selection_nearest"

# ----- planning, workers -------------------------------------------------------------------------------
PLAN_MS_PER_ACTION = "plan/ms_per_action"
WORKER_RESTARTS = "worker/restarts"

# ----- seconds ---------------------------------------------------------------------------------------
TIME = "time/"
ITERATION_PHASES = ("collect", "fit", "evaluate", "model_error", "scores", "checkpoint", "log")


def seconds(phase: str) -> str:
    """``time/<phase>_s``: an iteration's phase (``ITERATION_PHASES``), or ``iteration``, ``setup``,
    ``references``, ``finish``."""
    return f"{TIME}{phase}_s"


ITERATION_S = seconds("iteration")
LOG_S = seconds("log")
SETUP_S = seconds("setup")
REFERENCES_S = seconds("references")
FINISH_S = seconds("finish")


def model(key: str) -> str:
    """A fit's own number: ``model/<key>`` (its losses: ``loss``, ``forward``, ...)."""
    return f"{MODEL}{key}"


def group(g: int, key: str) -> str:
    """A test group's own metric: ``test/group<g>/<key>`` (``return``, ``model_error_1`` ...)."""
    return f"{TEST}group{g}/{key}"


def ref(g: int, key: str) -> str:
    """A test group's reference, logged once: ``ref/group<g>/<key>`` (``random_return`` ...)."""
    return f"{REF}group{g}/{key}"


REF_GROUP = REF + "group"  # the start of every ref(g, ...)


def group_pattern(key: str = "(.+)") -> str:
    """A regular expression of ``group`` names: group 1 the test group, then the key's own groups
    (``key`` a regular expression; default: any key, as group 2)."""
    return rf"^{TEST}group(\d+)/{key}$"


def ref_group_pattern(key: str = "(.+)") -> str:
    """``group_pattern`` for the references' ``ref(g, key)`` names."""
    return rf"^{REF}group(\d+)/{key}$"


# the episodes a model error is measured on, as the part of its name after the prefix: the run's own
# (test or eval_train) episodes, random-action episodes, the reference episodes every method of a seed shares
OWN, RANDOM, REFERENCE = "", "random/", "reference/"
ERROR_KINDS = (OWN, RANDOM, REFERENCE)
MEDIAN = "_median"  # the median over the dimensions of the scaled errors (without it: their mean)


def model_error(k: int, prefix: str = TEST, kind: str = OWN, median: bool = False) -> str:
    """The k-step model error: ``<prefix><kind>model_error_<k>[_median]``. ``prefix``: ``test/``,
    ``group(g, "")``, ``EVAL_TRAIN``; ``kind``: one of ``ERROR_KINDS``; ``median``: the median over the
    dimensions of the scaled errors (else their mean)."""
    return f"{prefix}{kind}model_error_{k}{MEDIAN if median else ''}"


def model_error_pattern(prefix: str = TEST, kind: str = OWN, median: bool | None = False, groups: bool = False) -> str:
    """A regular expression of ``model_error`` names whose group 1 is k: under ``prefix`` (``groups``: under
    any ``test/group<g>/`` instead), of ``kind``; ``median`` None matches both statistics."""
    import re

    where = r"test/group\d+/" if groups else re.escape(prefix)
    stat = {True: MEDIAN, False: "", None: f"(?:{MEDIAN})?"}[median]
    return f"^{where}{re.escape(kind)}model_error_(\\d+){stat}$"


# what older runs logged under another name (``tmcl report`` reads them under today's): a name, or a prefix
RENAMED = {"test/random_return": RANDOM_RETURN}
RENAMED_PREFIXES = {"train/model_error_": EVAL_TRAIN + "model_error_"}


def current_name(key: str) -> str:
    """``key`` as this version names it (an older run's name mapped, any other unchanged)."""
    if key in RENAMED:
        return RENAMED[key]
    for old, new in RENAMED_PREFIXES.items():
        if key.startswith(old):
            return new + key[len(old):]
    return key


def current_names(values: dict[str, Any]) -> dict[str, Any]:
    """A run's metrics under today's names; where a run has both (resumed across versions), today's wins."""
    out = {current_name(k): v for k, v in values.items() if current_name(k) != k}
    out.update({k: v for k, v in values.items() if current_name(k) == k})
    return out
