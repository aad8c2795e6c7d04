"""The ``tmcl`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A plain aligned text table (no dependency; readable in logs and in CI output)."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    line = lambda row: "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()  # noqa: E731
    return "\n".join([line(cells[0]), "  ".join("-" * w for w in widths)] + [line(r) for r in cells[1:]])


def _fmt_set(values: Sequence[float]) -> str:
    return "{" + ", ".join(f"{v:g}" for v in values) + "}"


def cmd_envs(args: argparse.Namespace) -> int:
    from tmcl.envs import SPECS

    rows = [
        (
            s.slug,
            s.gym_id,
            s.obs_dim,
            s.act_dim,
            s.episode_len,
            s.param_name,
            _fmt_set(s.train_params),
            "  ".join(_fmt_set(g) for g in s.test_groups),
        )
        for s in SPECS.values()
    ]
    headers = ("env", "gym id", "obs", "act", "steps", "randomized", "train", "test groups")
    print(format_table(headers, rows))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tmcl", description="T-MCL: dynamics generalization experiments.")
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("envs", help="list the randomized environments")
    e.set_defaults(func=cmd_envs)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
