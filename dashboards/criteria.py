"""A study's criteria, written down before its runs as a file, read by ``tmcl report --criteria FILE``.

The file (YAML) fixes what each verdict rests on, so the verdicts come from the runs by arithmetic, not by
reading tables::

    iterations: 7-9          # each run's metric averaged over these iterations ("final": its last one)
    level: 0.95              # of every t-interval
    criteria:
      - id: b
        title: "Fig. 6b: adaptive head selection"
        checks:                                 # the criterion is met when every check holds
          - {a: tmcl, b: tmcl_non_adaptive, expect: ahead}   # metric test/return unless named
        report: [test/group0/return, test/group1/return]      # the same pair, shown without a verdict

A check is one of:

- a paired one (``a`` and ``b``: a method or a variant label): per seed the difference a - b of ``metric``
  (``dashboards.tables.paired_values``: within one env and one amount of data, the seeds both ran), its mean,
  sample std and t-interval; ``expect``: ``ahead`` (the interval lies above 0), ``no_gain`` (it contains 0 or
  lies below), ``lower`` (it lies below 0), ``not_lower`` (it contains 0 or lies above), ``lower_every_seed``
  / ``higher_every_seed`` (every seed's difference), or ``report`` (no verdict);
- a one-sample one (``a`` alone): the runs' values of ``metric`` over seeds against ``value``; ``expect``:
  ``above`` (the interval lies above ``value``), ``mean_at_least`` (the mean is >= ``value``), or ``report``.

A check may set its own ``iterations`` (e.g. ``final`` for a final NMI ratio). A check with no seeds to
read (a method that did not run) does not hold, and says so.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dashboards.errors import SelectionError
from tmcl.metric_names import TEST_RETURN

from .tables import iteration_window, paired_values, run_values, t_interval, window_label

PAIRED = ("ahead", "no_gain", "lower", "not_lower", "lower_every_seed", "higher_every_seed", "report")
ONE_SAMPLE = ("above", "mean_at_least", "report")


class CriteriaError(SelectionError):
    """A criteria file that cannot be read as this module reads it (the message names the place): a refusal
    of ``tmcl report`` (exit 2, one line), before anything is made."""


@dataclass(frozen=True)
class Check:
    a: str
    b: str | None = None
    metric: str = TEST_RETURN
    expect: str = "ahead"
    value: float | None = None
    iterations: tuple[int, int] | None = None
    verdict: bool = True  # False: a ``report`` entry of its criterion, shown beside its checks

    def label(self) -> str:
        if self.b is None:
            return f"{self.a}: {self.metric}"
        return f"{self.a} - {self.b}: {self.metric}"


@dataclass(frozen=True)
class Criterion:
    id: str
    title: str
    checks: tuple[Check, ...]


@dataclass(frozen=True)
class Criteria:
    iterations: tuple[int, int] | None
    level: float
    criteria: tuple[Criterion, ...] = field(default_factory=tuple)


def load(path: str | Path) -> Criteria:
    """The criteria file at ``path``, checked whole (CriteriaError naming what is wrong and where)."""
    import yaml

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise CriteriaError(f"--criteria {path}: cannot be read ({type(e).__name__}: {e})") from None
    return parse(doc, str(path))


def parse(doc: Any, where: str = "criteria") -> Criteria:
    def bad(place: str, why: str) -> CriteriaError:
        return CriteriaError(f"{where}: {place} {why}")

    if not isinstance(doc, Mapping):
        raise bad("the file", "is not a mapping with `criteria:` (see dashboards/criteria.py)")
    _only(doc, {"iterations", "level", "criteria"}, "the file", bad)
    default = _window(doc.get("iterations", "final"), "iterations", bad)
    level = doc.get("level", 0.95)
    if not isinstance(level, int | float) or not 0 < level < 1:
        raise bad("level", f"{level!r} must be a number between 0 and 1 (e.g. 0.95)")
    items = doc.get("criteria")
    if not isinstance(items, list) or not items:
        raise bad("criteria", "must be a list of criteria, each with an id and checks")
    out, seen = [], set()
    for i, c in enumerate(items):
        place = f"criteria[{i}]"
        if not isinstance(c, Mapping):
            raise bad(place, "is not a mapping")
        _only(c, {"id", "title", "checks", "report"}, place, bad)
        cid = str(c.get("id", "")).strip()
        if not cid or cid in seen:
            raise bad(place, f"needs an id of its own (got {c.get('id')!r})")
        seen.add(cid)
        checks = c.get("checks")
        if not isinstance(checks, list) or not checks:
            raise bad(f"criterion {cid}", "needs a list of checks")
        parsed = [_check(x, default, f"criterion {cid}, checks[{j}]", bad) for j, x in enumerate(checks)]
        for k, metric in enumerate(c.get("report") or []):
            if not isinstance(metric, str):
                raise bad(f"criterion {cid}, report[{k}]", "must be a metric name")
            parsed += [Check(**{**ch.__dict__, "metric": metric, "expect": "report", "verdict": False})
                       for ch in parsed if ch.verdict and ch.metric == TEST_RETURN]
        out.append(Criterion(cid, str(c.get("title", "")), tuple(parsed)))
    return Criteria(default, float(level), tuple(out))


def _only(d: Mapping, keys: set[str], place: str, bad) -> None:
    unknown = sorted(set(d) - keys)
    if unknown:
        raise bad(place, f"has unknown keys {', '.join(map(str, unknown))} (known: {', '.join(sorted(keys))})")


def _window(value: Any, place: str, bad) -> tuple[int, int] | None:
    try:
        return iteration_window(None if value is None else str(value))
    except ValueError as e:
        raise bad(place, str(e)) from None


def _check(x: Any, default: tuple[int, int] | None, place: str, bad) -> Check:
    if not isinstance(x, Mapping):
        raise bad(place, "is not a mapping with a, b, metric, expect")
    _only(x, {"a", "b", "metric", "expect", "value", "iterations"}, place, bad)
    if not isinstance(x.get("a"), str) or ("b" in x and not isinstance(x["b"], str)):
        raise bad(place, "needs a (and for a paired check b): a method or variant label")
    expect = x.get("expect", "ahead")
    kinds = PAIRED if "b" in x else ONE_SAMPLE
    if expect not in kinds:
        raise bad(place, f"expect {expect!r}: a {'paired' if 'b' in x else 'one-sample'} check takes one of "
                         f"{', '.join(kinds)}")
    value = x.get("value")
    if "b" not in x and expect != "report" and not isinstance(value, int | float):
        raise bad(place, f"expect {expect} needs a number `value` to hold the runs against")
    window = _window(x["iterations"], f"{place} iterations", bad) if "iterations" in x else default
    return Check(a=x["a"], b=x.get("b"), metric=str(x.get("metric", TEST_RETURN)), expect=expect,
                 value=None if value is None else float(value), iterations=window)


def evaluate(criteria: Criteria, history: pd.DataFrame) -> pd.DataFrame:
    """One row per criterion, check and (env, amount of data): the seeds, the per-seed values, mean, sample
    std, t-interval, whether the check holds (None for ``report``), and the criterion's verdict (met where
    every check with a verdict holds, in that env and amount). ``history``: one row per run and iteration."""
    rows = []
    for c in criteria.criteria:
        for check in c.checks:
            rows += _rows(c, check, history, criteria.level)
    out = pd.DataFrame(rows)
    if out.empty:
        return out
    # a criterion is read per env and amount of data; a check with no runs there (env "") fails it everywhere
    scored = out[out["verdict_check"] & (out["expect"] != "report")]
    met = {}
    for cid, g in scored.groupby("criterion", sort=False):
        missing = bool((g["env"] == "").any())
        for key, part in g[g["env"] != ""].groupby(["env", "data"], sort=False):
            met[(cid, *key)] = not missing and bool(part["holds"].fillna(False).all())
        if missing:
            met[(cid, "", "")] = False
    out["met"] = [met.get((r.criterion, r.env, r.data)) if r.verdict_check and r.expect != "report" else None
                  for r in out.itertuples()]
    return out


def _rows(c: Criterion, check: Check, history: pd.DataFrame, level: float) -> list[dict[str, Any]]:
    base = {"criterion": c.id, "title": c.title, "check": check.label(), "metric": check.metric,
            "iterations": window_label(check.iterations), "expect": check.expect
            + (f" {check.value:g}" if check.value is not None else ""), "verdict_check": check.verdict}
    if check.b is not None:
        p = paired_values(history, check.b, check.metric, check.iterations, variants=[check.a])
        groups = [(k, g["diff"].to_numpy(), g["seed"].tolist()) for k, g in p.groupby(["env", "data"], sort=False)]
    else:
        v = run_values(history, check.metric, check.iterations).dropna(subset=["value"])
        v = v[(v["variant"] == check.a) | (v["method"] == check.a)]
        groups = [(k, g.sort_values("seed")["value"].to_numpy(), sorted(g["seed"].tolist()))
                  for k, g in v.groupby(["env", "data"], sort=False)]
    if not groups:
        # env and data "" (not None): a key groupby keeps, so the criterion it belongs to is not met
        return [{**base, "env": "", "data": "", "seeds": "", "per_seed": "", "n": 0, "mean": np.nan,
                 "std": np.nan, "ci_low": np.nan, "ci_high": np.nan,
                 "holds": None if check.expect == "report" else False, "why": "no runs to read"}]
    rows = []
    for (env, data), x, seeds in groups:
        mean, std, lo, hi = t_interval(x, level)
        rows.append({**base, "env": env, "data": data, "seeds": ",".join(map(str, seeds)),
                     "per_seed": ",".join(f"{v:.4g}" for v in x), "n": len(x), "mean": mean, "std": std,
                     "ci_low": lo, "ci_high": hi, "holds": _holds(check, x, lo, hi, mean), "why": ""})
    return rows


def _holds(check: Check, x: np.ndarray, lo: float, hi: float, mean: float) -> bool | None:
    e = check.expect
    if e == "report":
        return None
    if e == "lower_every_seed":
        return bool(len(x) and (x < 0).all())
    if e == "higher_every_seed":
        return bool(len(x) and (x > 0).all())
    if e == "mean_at_least":
        return bool(np.isfinite(mean) and mean >= check.value)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return False  # one seed: no interval to read
    return {"ahead": lo > 0, "no_gain": lo <= 0, "lower": hi < 0, "not_lower": hi >= 0,
            "above": lo > (check.value or 0.0)}[e]


def markdown(table: pd.DataFrame, digits: int = 3) -> str:
    """The verdicts: per criterion its checks with their intervals, then met / not met."""
    if table.empty:
        return "No criterion could be read.\n"
    lines = []
    for cid, g in table.groupby("criterion", sort=False):
        first = g.iloc[0]
        verdicts = {bool(m) for m in g["met"] if m is not None}
        verdict = "report only" if not verdicts else ("**met**" if verdicts == {True} else "**not met**")
        lines += [f"### ({cid}) {first['title']}: {verdict}", "",
                  "| check | env | iterations | expect | seeds | per seed | mean | sample std | 95 % interval | holds |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in g.itertuples():
            interval = "–" if not np.isfinite(r.ci_low) else f"[{r.ci_low:+.{digits}g}, {r.ci_high:+.{digits}g}]"
            holds = {True: "yes", False: "no", None: "–"}[r.holds] + (f" ({r.why})" if r.why else "")
            lines.append(f"| {r.check} | {r.env or '–'} | {r.iterations} | {r.expect} | {r.seeds or '–'} | "
                         f"{r.per_seed or '–'} | {r.mean:.{digits}g} | {r.std:.{digits}g} | {interval} | {holds} |")
        lines.append("")
    return "\n".join(lines)


def summary(table: pd.DataFrame) -> list[tuple[str, str, str]]:
    """(id, title, met / not met / report only) per criterion, in the file's order."""
    out = []
    for cid, g in table.groupby("criterion", sort=False):
        verdicts = {bool(m) for m in g["met"] if m is not None}
        out.append((cid, g.iloc[0]["title"], "report only" if not verdicts else
                    ("met" if verdicts == {True} else "not met")))
    return out

