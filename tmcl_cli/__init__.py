"""The ``tmcl`` command line: above every layer it starts (the core ``tmcl``, the Ray runtime ``workers``,
the Tune runner ``sweeps``, the reports ``dashboards``), none of which imports it. Each command imports the
layer it runs only when it runs (``tmcl envs`` loads neither torch nor Ray); the errors a user can fix come
from each layer's ``errors`` module, which imports nothing."""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from pathlib import Path

from dashboards.errors import ReportOutputError, SelectionError
from sweeps.errors import SweepInterrupted
from tmcl.errors import ConfigError, DeviceError, OutputPathError, StateFileError
from workers.errors import (
    CheckpointError,
    ClusterError,
    DivergedError,
    FaultSpecError,
    ModelLoadError,
    ResourceError,
    RunDirError,
    TrackingError,
)

WIDTH = 100  # tables fit a 100-column terminal
NBSP = "\u00a0"  # a space that a table never breaks a cell at (e.g. inside "{0.25, 0.375}")


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]], width: int = WIDTH) -> str:
    """A plain aligned text table (no dependency; readable in logs and in CI output), at most ``width``
    columns wide: the widest columns are narrowed and their cells wrapped onto continuation lines."""
    import textwrap

    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    # a column is never narrower than its longest word (cells wrap at spaces only)
    floor = [max(len(w) for row in cells for w in row[i].split(" ")) for i in range(len(headers))]
    while sum(widths) + 2 * (len(widths) - 1) > width:
        shrinkable = [j for j in range(len(widths)) if widths[j] > floor[j]]
        if not shrinkable:
            break
        widths[max(shrinkable, key=lambda j: widths[j])] -= 1

    def lines(row: list[str]) -> list[str]:
        wrapped = [textwrap.wrap(c, w, break_on_hyphens=False, break_long_words=False) or [""]
                   for c, w in zip(row, widths, strict=True)]
        out = []
        for k in range(max(len(w) for w in wrapped)):
            parts = [(w[k] if k < len(w) else "").replace(NBSP, " ").ljust(n) for w, n in zip(wrapped, widths,
                                                                                         strict=True)]
            out.append("  ".join(parts).rstrip())
        return out

    body = [line for r in cells[1:] for line in lines(r)]
    return "\n".join(lines(cells[0]) + ["  ".join("-" * w for w in widths)] + body)


def _fmt_set(values: Sequence[float]) -> str:
    return "{" + f",{NBSP}".join(f"{v:g}" for v in values) + "}"


def cmd_envs(args: argparse.Namespace) -> int:
    import textwrap

    from tmcl.envs import SPECS, VARIANT_NOTES, VARIANTS

    rows = [
        (
            s.slug,
            s.obs_dim,
            s.act_dim,
            s.episode_len,
            s.param_name,
            _fmt_set(s.train_params),
            "  ".join(_fmt_set(g) for g in s.test_groups),
        )
        for s in SPECS.values()
    ]
    headers = ("env", "obs", "act", "steps", "randomized", "train", "test groups")
    print(format_table(headers, rows))
    for slug, note in VARIANT_NOTES.items():
        print("\n" + textwrap.fill(f"variant {slug}: {note}", WIDTH))
    ids = ", ".join(s.gym_id for s in [*SPECS.values(), *VARIANTS.values()])
    print("\n" + textwrap.fill(f"gymnasium ids (registered by `import tmcl`): {ids}", WIDTH))
    return 0


def cmd_methods(args: argparse.Namespace) -> int:
    from tmcl.methods import all_methods

    rows = [
        (m.name, m.title,
         ", ".join([f"algo={m.algo}"] * (m.algo != "ensemble") + [f"{k}={v}" for k, v in m.overrides.items()])
         or "(defaults)", m.summary)
        for m in all_methods().values()
    ]
    print(format_table(("method", "title", "config", "what"), rows))
    return 0


def cmd_presets(args: argparse.Namespace) -> int:
    import textwrap

    from tmcl.presets import PRESETS

    rows = []
    for p in PRESETS.values():
        rows.append((p.name, "(all envs)", ", ".join(f"{k}={v}" for k, v in p.sizes().items()) or "(defaults)", p.summary))
        for env in p.envs():
            rows.append(("", env, ", ".join(f"{k}={v}" for k, v in p.env_sizes(env).items()), ""))
    print(format_table(("preset", "env", "config", "what"), rows))
    for p in PRESETS.values():
        for note in p.notes:
            print("\n" + textwrap.fill(f"{p.name}: {note}", WIDTH, subsequent_indent="  "))
    return 0


def _summary(summary) -> None:
    """The table at the end of a run, the random-action floor, and where to browse the run."""
    from tmcl import metric_names as names

    keys = ["iteration", "env_steps", names.TRAIN_RETURN, names.TEST_RETURN, names.ASSIGNMENT_NMI,
            names.PLAN_MS_PER_ACTION]
    if not summary.has_heads:  # a family without heads (Family.has_heads)
        keys.remove(names.ASSIGNMENT_NMI)
    rows = [[_fmt(r.get(k)) for k in keys] for r in summary.history]
    print()
    print(format_table(keys, rows))
    final = summary.final.get(names.TEST_RETURN, float("nan"))
    line = f"\nunseen-env return: {final:.1f} (final iteration)   random actions: {summary.random_return:.1f}"
    if names.NORMALIZED_RETURN in summary.final:  # where the env has a true-dynamics reference
        line += f"   normalized: {summary.final[names.NORMALIZED_RETURN]:.2f} (1 = MPC with the true dynamics)"
    steps = sorted(int(m.group(1)) for m in (re.match(names.model_error_pattern(), k) for k in summary.final) if m)
    if steps:  # the run's own test episodes, then the episodes every method of the seed shares
        kinds = [(kind, name) for kind, name in zip(names.ERROR_KINDS, ("own", "random", "reference"), strict=True)
                 if names.model_error(steps[0], kind=kind) in summary.final]

        def err(kind: str, k: int) -> str:  # the median over dimensions, the mean beside it
            f = summary.final
            median = f.get(names.model_error(k, kind=kind, median=True))
            mean = f"{f[names.model_error(k, kind=kind)]:.3g}"
            return mean if median is None else f"{median:.3g} ({mean})"

        line += (f"\nmodel error on unseen dynamics ({' / '.join(n for _, n in kinds)} episodes; median over "
                 "dimensions, mean in brackets): " + ", ".join(
                     f"{k}-step " + " / ".join(err(kind, k) for kind, _ in kinds) for k in steps))
    print(line)
    print(f"run dir: {summary.run_dir}   MLflow run: {summary.run_id}")
    from workers.infra.tracking import browse_hint, experiment_of, masked

    print(browse_hint(summary.tracking_uri, experiment_of(summary.tracking_uri, summary.run_id)))
    print(f"its model:  workers.infra.model_flavor.load_model('runs:/{summary.run_id}/model')  (the ensemble's: model(obs, act, context); the baseline families': docs/baselines.md)")
    print(f"report: tmcl report --runs {summary.run_id} --tracking-uri {masked(summary.tracking_uri)} --out reports/{summary.run_id}")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def cmd_train(args: argparse.Namespace) -> int:
    from tmcl import config

    overrides = list(args.set or [])
    if args.num_workers is not None:
        overrides.append(f"run.num_workers={args.num_workers}")
    cfg = config.resolve(args.env, args.method, args.preset, args.seed, overrides)
    from workers.runtime import commands  # Ray and MLflow are imported only once the config is valid

    summary = commands.train(cfg, args.run_dir, args.tracking_uri, args.experiment,
                             progress=not args.no_progress,
                           register_model=args.register_model, resource_wait_s=args.wait_for_resources)
    _summary(summary)
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    from workers.runtime import commands

    summary = commands.resume(args.run_dir, progress=not args.no_progress, tracking_uri=args.tracking_uri,
                              resource_wait_s=args.wait_for_resources, allow_code_change=args.allow_code_change)
    _summary(summary)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    if args.list:
        from tmcl.sweeps import SWEEPS

        rows = [(s.name, len(s.variants), ", ".join(v.short for v in s.variants), s.summary) for s in SWEEPS.values()]
        print(format_table(("sweep", "variants", "runs (x envs x seeds)", "what"), rows))
        print("\nH, M, N: model.num_heads, train.segment_len, plan.selection_len (the paper's symbols)")
        return 0
    from sweeps import runner

    if args.resume:
        result = runner.resume_sweep(args.resume, tracking_uri=args.tracking_uri,
                                     resource_wait_s=args.wait_for_resources,
                                     allow_code_change=args.allow_code_change)
    else:
        if not args.name or not args.env:
            raise ConfigError("give a sweep name and --env (e.g. `tmcl sweep ablate-heads --env pendulum`), "
                              "or --list, or --resume PATH")
        envs = [e.strip() for e in args.env.split(",") if e.strip()]
        only = [v.strip() for v in args.only.split(",") if v.strip()] if args.only else None
        if not 0 <= args.max_failures <= 100:
            raise ConfigError(f"--max-failures={args.max_failures}: give 0 to 100 retries per trial")
        result = runner.run_sweep(name=args.name, envs=envs, preset=args.preset, seeds=args.seeds,
                                  overrides=args.set or [], tracking_uri=args.tracking_uri,
                                  experiment=args.experiment, max_concurrent=args.max_concurrent,
                                  storage_path=args.storage_path, only=only,
                                  resource_wait_s=args.wait_for_resources, max_failures=args.max_failures)
    print()
    print(format_table(list(result.table.columns), result.table.itertuples(index=False)))
    failed = result.trials[result.trials["error"] != ""]
    if len(failed):
        print(f"\n{len(failed)} trial(s) failed: {', '.join(failed['variant'])}")
    print(f"\nsweep dir: {result.path}   MLflow parent run: {result.parent_run_id}")
    print(f"resume it: tmcl sweep --resume {result.path}")
    from workers.infra.tracking import browse_hint, experiment_of, masked

    print(browse_hint(result.tracking_uri, experiment_of(result.tracking_uri, result.parent_run_id)))
    logged = None if args.no_report else _sweep_report(result)
    if logged is not None:
        print(f"its report: {logged} (and the parent run's artifacts, report/)")
    print(f"report: tmcl report --sweep {result.parent_run_id} --tracking-uri {masked(result.tracking_uri)} "
          f"--out reports/{Path(str(result.path)).name}")
    return 1 if len(failed) else 0


def _sweep_report(result) -> str | None:
    """The report of a sweep that ended (``tmcl report --sweep``), written into its directory (a temporary
    one where Tune's storage is a URI) and logged to its parent run. A report that fails does not fail the
    sweep: one line says why. Returns where report.html is, or None."""
    import tempfile

    from workers.infra.tracking import masked

    local = not isinstance(result.path, str)
    out = Path(result.path) / "report" if local else Path(tempfile.mkdtemp(prefix="tmcl-sweep-report-"))
    try:
        # matplotlib and the report's imports inside: a failure there is the report's too
        from dashboards import report

        rep = report.report(out, result.tracking_uri, sweep=result.parent_run_id, echo=lambda _line: None)
    except Exception as e:  # noqa: BLE001 - the sweep's runs are all tracked; the report can be made again
        print(f"[tmcl] the sweep's report failed ({type(e).__name__}: {e}); make it with `tmcl report --sweep "
              f"{result.parent_run_id} --tracking-uri {masked(result.tracking_uri)} --out DIR`")
        return None
    return str(rep.html) if local else None


def _iteration_window(text: str):
    from dashboards.tables import iteration_window

    try:
        return iteration_window(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def cmd_report(args: argparse.Namespace) -> int:
    from dashboards import report  # MLflow, pandas and matplotlib only for this command

    run_ids = args.runs.split(",") if args.runs is not None else None
    rep = report.report(args.out, args.tracking_uri, args.experiment, args.sweep, run_ids,
                        log_to=args.log_to_run,
                        error_summary=args.error_summary, paired_iterations=args.paired_iterations,
                        csv_folder=args.from_csv, criteria_file=args.criteria, force=args.force)
    print()
    print(rep.results_markdown)
    for note in rep.notes:
        print(f"left out: {note}")
    print(f"report: {rep.html}   figures and tables beside it in {rep.out_dir}")
    if rep.logged_to:
        whose = "the sweep's parent run" if rep.logged_to == args.sweep and not args.log_to_run else "run"
        print(f"logged to {whose} {rep.logged_to} (artifacts report/)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tmcl import __version__
    from tmcl.envs import SPECS, VARIANTS
    from tmcl.methods import built_in_names
    from tmcl.presets import PRESETS

    envs, methods, presets = ", ".join([*SPECS, *VARIANTS]), ", ".join(built_in_names()), ", ".join(PRESETS)
    p = argparse.ArgumentParser(prog="tmcl", description="T-MCL: dynamics generalization experiments "
                                "(Seo et al., NeurIPS 2020) on Ray, tracked in MLflow.")
    p.add_argument("--version", action="version", version=f"tmcl {__version__}")
    verbose = argparse.ArgumentParser(add_help=False)
    verbose.add_argument("--verbose", action="store_true", help="show Ray's and MLflow's INFO logs")

    def wait(cmd: argparse.ArgumentParser) -> None:
        cmd.add_argument("--wait-for-resources", type=float, default=None, metavar="SECONDS",
                         help="on a joined cluster (RAY_ADDRESS), how long to wait for nodes to join until the run's "
                              "actors fit (default $TMCL_RESOURCE_WAIT_S, else 900; 0 on the command's own cluster)")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("envs", help="list the randomized environments").set_defaults(func=cmd_envs)
    sub.add_parser("methods", help="list the methods").set_defaults(func=cmd_methods)
    sub.add_parser("presets", help="list the presets").set_defaults(func=cmd_presets)

    t = sub.add_parser("train", help="run one experiment on Ray, tracked in MLflow", parents=[verbose])
    t.add_argument("--env", required=True, metavar="ENV", help=f"one of {envs} (see `tmcl envs`)")
    t.add_argument("--method", default="tmcl", metavar="METHOD",
                   help=f"one of {methods} (see `tmcl methods`; default tmcl)")
    t.add_argument("--preset", default="quick", metavar="PRESET",
                   help=f"one of {presets} (see `tmcl presets`; default quick)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config key, e.g. model.num_heads=5")
    t.add_argument("--tracking-uri", default=None,
                   help="MLflow URI (default $MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    t.add_argument("--experiment", default="tmcl", help="MLflow experiment name (default tmcl)")
    t.add_argument("--run-dir", default=None,
                   help="where checkpoints go (default runs/<method>-<env>-s<seed>-<time>)")
    t.add_argument("--num-workers", type=int, default=None, help="rollout worker actors (run.num_workers)")
    t.add_argument("--no-progress", action="store_true", help="no progress bars")
    t.add_argument("--register-model", metavar="NAME", default=None,
                   help="register the final model in MLflow's model registry under NAME")
    wait(t)
    t.set_defaults(func=cmd_train)

    from tmcl.sweeps import SWEEPS

    w = sub.add_parser("sweep", help="run a registered sweep on Ray Tune (see --list)", parents=[verbose])
    w.add_argument("name", nargs="?", metavar="NAME",
                   help=f"one of {', '.join(SWEEPS)} (see `tmcl sweep --list`)")
    w.add_argument("--list", action="store_true", help="list the sweeps")
    w.add_argument("--resume", metavar="PATH", help="continue an interrupted sweep from its directory")
    w.add_argument("--allow-code-change", action="store_true",
                   help="with --resume: continue with other code (commit, source files, library versions) than the "
                        "sweep's; its runs are then tagged tmcl.resumed_commits and tmcl.resumed_sources")
    w.add_argument("--env", metavar="ENV[,ENV...]", help=f"env(s), comma separated: {envs}")
    w.add_argument("--preset", default="quick", metavar="PRESET", help=f"one of {presets} (default quick)")
    w.add_argument("--seeds", type=int, default=3, help="seeds per configuration (default 3)")
    w.add_argument("--only", metavar="VARIANT[,VARIANT...]",
                   help="run only these of the sweep's variants (names as `tmcl sweep --list` shows them, e.g. tmcl-H2)")
    w.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key in every trial")
    w.add_argument("--tracking-uri", default=None,
                   help="MLflow URI (default $MLFLOW_TRACKING_URI or sqlite:///mlflow.db); with --resume: the sweep's "
                        "store with its password, which the sweep's state leaves out")
    w.add_argument("--experiment", default=None, help="MLflow experiment (default sweep-<name>)")
    w.add_argument("--max-concurrent", type=int, default=0, help="trials at once (default: as resources allow)")
    w.add_argument("--max-failures", type=int, default=2,
                   help="retries of a trial from its last checkpoint, each a failure or a reclaimed spot node "
                        "(default 2; a resumed sweep keeps its own)")
    w.add_argument("--storage-path", default=None,
                   help="Tune storage (default results/sweeps; shared on clusters)")
    w.add_argument("--no-report", action="store_true",
                   help="do not write the sweep's report into its directory and parent run when it ends (about 20 s "
                        "on 2 cores; `tmcl report --sweep` makes it later)")
    wait(w)
    w.set_defaults(func=cmd_sweep)

    rp = sub.add_parser("report", help="figures, tables and an HTML report of tracked runs", parents=[verbose])
    which = rp.add_mutually_exclusive_group(required=True)
    which.add_argument("--experiment", help="every finished run of this MLflow experiment")
    which.add_argument("--sweep", metavar="RUN_ID", help="the runs of a sweep, by its parent run id")
    which.add_argument("--runs", metavar="ID,...", help="these run ids, comma separated")
    which.add_argument("--from-csv", metavar="DIR", default=None,
                       help="no store: rebuild the tables and the figures drawn from metrics of the report in DIR from "
                            "its history.csv, runs.csv and configs.csv (assignment tables and context vectors need "
                            "the store: the ones in DIR are kept)")
    rp.add_argument("--tracking-uri", default=None,
                    help="MLflow URI (default $MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    rp.add_argument("--out", required=True, metavar="DIR",
                    help="where report.html and its figures and tables go (refused where it holds a link, or a "
                         "file no report of tmcl wrote, of a name the report writes: DIR/.tmcl-report.json lists "
                         "those it wrote)")
    rp.add_argument("--force", action="store_true",
                    help="replace files of the report's names in --out that no report of tmcl wrote there, or "
                         "that were edited since (never a link)")
    rp.add_argument("--log-to-run", metavar="RUN_ID", default=None,
                    help="also log the report as artifacts report/ of this MLflow run (of the same store; a sweep's "
                         "report goes to its parent run without it)")
    rp.add_argument("--error-summary", choices=("median", "mean"), default="median",
                    help="the model errors' summary over dimensions drawn and listed first (default median: the "
                         "mean is dominated by a few drifting dimensions; the tables keep both)")
    rp.add_argument("--criteria", metavar="FILE", default=None,
                    help="a study's criteria (YAML, fixed before its runs: dashboards/criteria.py says how): their "
                         "verdicts in criteria.md, criteria.csv and at the top of report.html")
    rp.add_argument("--paired-iterations", metavar="A-B", default=None, type=_iteration_window,
                    help="the paired table's statistic: each run's metric averaged over iterations A..B inclusive "
                         "(e.g. 7-9; default: the final iteration)")
    rp.set_defaults(func=cmd_report)

    r = sub.add_parser("resume", help="continue an interrupted run from its last completed iteration",
                       parents=[verbose])
    r.add_argument("run_dir")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--tracking-uri", default=None,
                   help="the run's store with its password, which run.json leaves out (or set TMCL_TRACKING_PASSWORD)")
    r.add_argument("--allow-code-change", action="store_true",
                   help="resume with other code (commit, source files, library versions) than the checkpoint's; "
                        "the run is then tagged tmcl.resumed_commits with this commit and tmcl.resumed_sources with "
                        "both source digests")
    wait(r)
    r.set_defaults(func=cmd_resume)
    return p


# errors that are the user's to fix: a clear message and exit code 2, no traceback (DiskFullError is an
# OutputPathError)
USER_ERRORS = (ConfigError, TrackingError, RunDirError, CheckpointError, SelectionError, ResourceError, DeviceError,
               ClusterError, FaultSpecError, OutputPathError, ModelLoadError, ReportOutputError,
               StateFileError)


def main(argv: Sequence[str] | None = None) -> int:
    import os

    from workers.infra import ray_session

    args = build_parser().parse_args(argv)
    if not getattr(args, "verbose", False):
        os.environ.setdefault("TMCL_QUIET", "1")  # workers.infra.tracking.quiet: Ray's and MLflow's INFO lines
    ray_session.end_on_signals()  # SIGTERM and SIGHUP end any command as Ctrl-C does, from here on
    try:
        code = args.func(args)
        sys.stdout.flush()  # here, not at exit: a reader that left is handled below
        return code
    except BrokenPipeError:  # the output piped into a reader that stopped early (`tmcl envs | head -2`)
        # Python's own recipe: what is still buffered goes to /dev/null so the exit's flush cannot fail too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13  # as if killed by SIGPIPE, as the shell's own tools end
    except KeyboardInterrupt as e:  # Ctrl-C, SIGTERM, SIGHUP: the run is already marked KILLED, and resumable
        import signal

        signum = getattr(e, "signum", signal.SIGINT)  # ray_session.Terminated for SIGTERM and SIGHUP
        ray_session.stop_started_processes()  # nothing this command started outlives it
        hint = {"train": " (continue it with `tmcl resume RUN_DIR`)", "resume": " (run the same resume again)",
                "sweep": " (continue it with `tmcl sweep --resume SWEEP_DIR`)"}.get(args.command, "")
        how = "" if signum == signal.SIGINT else f" by {signal.Signals(signum).name}"
        print(f"tmcl {args.command}: interrupted{how}{hint}", file=sys.stderr)
        return 128 + signum
    except SweepInterrupted as e:  # the sweep's state saved, its runs ended KILLED
        ray_session.stop_started_processes()
        print(f"tmcl {args.command}: {e}", file=sys.stderr)
        return 128 + e.signum
    except USER_ERRORS as e:
        print(f"tmcl {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:
        diverged = e if isinstance(e, DivergedError) else _diverged(e)
        if diverged is not None:
            print(f"tmcl {args.command}: the run failed: {diverged}", file=sys.stderr)
            return 1
        raise


def _diverged(e: BaseException) -> DivergedError | None:
    """A learner's DivergedError arrives wrapped in Ray's task error (its ``cause``)."""
    cause = getattr(e, "cause", None) or e.__cause__
    return cause if isinstance(cause, DivergedError) else None
