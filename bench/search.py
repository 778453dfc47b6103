"""The search two benchmarks share (`kites bench e2e`, `kites bench display`): the most kites for
which a try passes, and the command line that bounds it (``--range LO HI``, ``--step N``,
``--seconds S``), checked in one place.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace

from bench import release


@dataclass(frozen=True)
class Plan:
    lo: int
    hi: int
    step: int  # the bisection stops when the bracket is this narrow
    warmup_s: float  # before each try's measured window
    seconds: float  # measured


def largest_passing(lo: int, hi: int, step: int, passes) -> tuple[int, list[int]]:
    """The largest n in [1, hi] for which ``passes(n)`` (assumed monotone: true up to some n), to
    within ``step``, and the n tried in order. The search starts at ``lo`` and goes up from there,
    or down (halving towards 1) if ``lo`` fails; 0 only if 1 kite fails. ``passes`` is called once per n."""
    tried = []

    def check(n: int) -> bool:
        tried.append(n)
        return passes(n)

    if check(lo):
        if hi <= lo or check(hi):
            return max(lo, hi), tried
        good, bad = lo, hi
    else:
        good, bad = 0, lo
        while good == 0 and bad > 1:  # down by halves until one passes
            n = max(1, bad // 2)
            if check(n):
                good = n
            else:
                bad = n
        if good == 0:
            return 0, tried
        step = max(1, min(step, good // 4))  # below lo, to within a quarter of the count found
    while bad - good > step:
        mid = (good + bad) // 2
        if check(mid):
            good = mid
        else:
            bad = mid
    return good, tried


def add_arguments(parser: argparse.ArgumentParser, quick: Plan) -> None:
    """--quick, --smoke, --json (``release``'s) and the search's own options."""
    release.add_common_arguments(parser, f"kites from {quick.lo} to {quick.hi} to within {quick.step}, "
                                         f"{quick.seconds:g} s each (a few minutes)")  # fmt: skip
    parser.add_argument("--range", nargs=2, type=int, metavar=("LO", "HI"), help="the kites to search between")
    parser.add_argument("--step", type=int, metavar="N", help="stop when the answer is known to within N kites")
    parser.add_argument("--seconds", type=float, metavar="S", help="seconds measured per try")


def plan_of(args: argparse.Namespace, command: str, full: Plan, quick: Plan, smoke: Plan) -> Plan | None:
    """The plan ``args`` ask for; None after one line on stderr naming a bad option."""
    plan = smoke if args.smoke else quick if args.quick else full
    if args.range is not None:
        lo, hi = args.range
        if not 1 <= lo <= hi <= 10_000:
            print(f"{command}: --range: must be 1 <= LO <= HI <= 10000, got {lo} {hi}", file=sys.stderr)
            return None
        plan = replace(plan, lo=lo, hi=hi)
    if args.step is not None:
        if args.step < 1:
            print(f"{command}: --step: must be >= 1, got {args.step}", file=sys.stderr)
            return None
        plan = replace(plan, step=args.step)
    if args.seconds is not None:
        if not (math.isfinite(args.seconds) and 1 <= args.seconds <= 600):
            print(f"{command}: --seconds: must be 1 to 600, got {args.seconds}", file=sys.stderr)
            return None
        plan = replace(plan, seconds=args.seconds)
    return plan
