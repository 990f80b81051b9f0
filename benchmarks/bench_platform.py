"""What this computer gives a 100 Hz loop before any of our code runs, and what the stall witness costs.

    python benchmarks/bench_platform.py               # 60 s at 100 Hz, then 20 s at the witness's 500 Hz
    python benchmarks/bench_platform.py --seconds 300 # as long as a timing stage's replays

Runs :func:`gaittools.runtime.witness.platform_check`: one empty loop per core at once (SCHED_FIFO 90
and locked memory where allowed), and prints per core the late wake-ups (≥ 1 ms, ≥ 10 ms: a missed
deadline with no work at all) and the stalls ≥ 5 ms seen on every core at once (the machine
stopped). The 500 Hz run is the witness of the timing stage (``timing.witness``); its CPU share is
what the witness takes from the adaptation worker's core. Machine-dependent figures: printed only.
"""

from __future__ import annotations

import argparse

from gaittools.runtime.witness import (
    WITNESS_PERIOD_S,
    format_platform_check,
    platform_check,
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="the 100 Hz check (default 60 s)")
    p.add_argument("--witness-seconds", type=float, default=20.0, help="the witness's check (default 20 s; 0: skip)")
    a = p.parse_args()
    print(format_platform_check(platform_check(seconds=a.seconds, period_s=0.01, progress=False)))
    if a.witness_seconds > 0:
        print(format_platform_check(platform_check(seconds=a.witness_seconds, period_s=WITNESS_PERIOD_S,
                                                   rt_priority=1, progress=False)))


if __name__ == "__main__":
    main()
