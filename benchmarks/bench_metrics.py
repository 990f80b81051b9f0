"""Timing of gaittools.metrics on a synthetic prediction table (default 10^6 samples at 100 Hz).

Usage: python benchmarks/bench_metrics.py [--samples N] [--repeats R]

Prints the best-of-R wall time of each piece and of the whole ``evaluate_predictions`` call.
Single-threaded (thread pools pinned to 1) so the figures are comparable across machines.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from gaittools.conventions import SAMPLING_RATE_HZ, decode_phase, encode_phase  # noqa: E402
from gaittools.metrics import (  # noqa: E402
    circular_error,
    cycle_r2,
    cycle_rmse_pct,
    detect_heel_strikes,
    evaluate_predictions,
    match_events,
)


def synthetic_table(n_samples: int, *, n_participants: int = 5, seed: int = 0) -> pd.DataFrame:
    """Per-sample predictions of stroke-like walking: 1.45 ± 0.24 s cycles, 15 trials each,
    prediction = truth + a 30 ms lag + angular noise (≈ 3 %GC) + rare spurious jumps."""
    rng = np.random.default_rng(seed)
    fs = SAMPLING_RATE_HZ
    per_trial = -(-n_samples // (n_participants * 15)) + 250  # at least n_samples in all
    frames = []
    for p in range(n_participants):
        for t in range(15):
            lengths = np.clip(rng.normal(1.45, 0.24, per_trial // 100 + 10) * fs, 80, 250).astype(int)
            lengths = lengths[np.cumsum(lengths) <= per_trial]
            tau = np.concatenate([np.arange(n) / n for n in lengths])
            cycle = np.repeat(np.arange(lengths.size), lengths)
            tau_hat = np.roll(tau, 3) + 0.03 * rng.standard_normal(tau.size)
            jumps = rng.integers(0, tau.size, max(1, tau.size // 5000))
            tau_hat[jumps] += 0.6
            s, c = encode_phase(tau)
            sh, ch = encode_phase(tau_hat)
            frames.append(
                pd.DataFrame(
                    {
                        "participant": f"S{p + 1:02d}",
                        "trial": f"T{t + 1}",
                        "cycle": cycle,
                        "time_s": np.arange(tau.size) / fs,
                        "sin": s,
                        "cos": c,
                        "sin_hat": sh,
                        "cos_hat": ch,
                    }
                )
            )
    return pd.concat(frames, ignore_index=True)


def best_of(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    frame = synthetic_table(args.samples)
    n = len(frame)
    tau = decode_phase(frame["sin"].to_numpy(), frame["cos"].to_numpy())
    tau_hat = decode_phase(frame["sin_hat"].to_numpy(), frame["cos_hat"].to_numpy())
    cycle = (frame["participant"] + "/" + frame["trial"]).factorize()[0] * 10_000 + frame["cycle"].to_numpy()
    arrays = {c: frame[c].to_numpy() for c in ("sin", "cos", "sin_hat", "cos_hat")}
    est = detect_heel_strikes(tau_hat) / SAMPLING_RATE_HZ
    ref = detect_heel_strikes(tau) / SAMPLING_RATE_HZ

    rows = [
        ("decode_phase (truth + prediction)", lambda: (decode_phase(arrays["sin"], arrays["cos"]), decode_phase(arrays["sin_hat"], arrays["cos_hat"]))),
        ("circular_error", lambda: circular_error(tau_hat, tau)),
        ("cycle_rmse_pct", lambda: cycle_rmse_pct(tau_hat, tau, cycle=cycle)),
        ("cycle_r2", lambda: cycle_r2(arrays["sin_hat"], arrays["cos_hat"], arrays["sin"], arrays["cos"], cycle=cycle)),
        ("detect_heel_strikes (one sequence)", lambda: detect_heel_strikes(tau_hat)),
        (f"match_events ({est.size} est, {ref.size} ref)", lambda: match_events(est, ref)),
        ("evaluate_predictions (everything)", lambda: evaluate_predictions(frame)),
    ]
    print(f"gaittools.metrics benchmark: {n} samples, {frame.groupby(['participant', 'trial', 'cycle']).ngroups} cycles, "
          f"best of {args.repeats}, single thread")
    for name, fn in rows:
        print(f"  {name:<45s} {1000 * best_of(fn, args.repeats):8.1f} ms")
    _, parts, summary = evaluate_predictions(frame)
    print(f"  (sanity: group RMSE {summary['rmse_pct']['mean']:.2f} %GC, F1 {summary['f1']['mean']:.3f}, "
          f"timing {summary['hs_timing_error_ms']['mean']:.1f} ms, n = {summary['hs_timing_error_ms']['n']})")


if __name__ == "__main__":
    main()
