"""Stage ``simulate``: the synthetic cohort in the real raw formats (only for ``data.source: synthetic``).

Reads ``seed``, ``data.raw_nonan``, ``data.raw_exo``, ``data.truth`` and the ``simulate:`` section
of params.yaml; writes those three directories. All logic is in :mod:`gaittools.simulate`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from gaittools.params import get, load_params
from gaittools.simulate import simulate_cohort


def main(argv: list[str]) -> int:
    params = load_params(argv[1] if len(argv) > 1 else "params.yaml")
    source = get(params, "data.source")
    if source != "synthetic":
        print(f"params: data.source is {source!r}: the simulate stage only runs for 'synthetic' "
              "(bring real files to data.raw_nonan / data.raw_exo instead)", file=sys.stderr)
        return 2
    summary = simulate_cohort(
        get(params, "simulate"),
        raw_nonan=Path(get(params, "data.raw_nonan")),
        raw_exo=Path(get(params, "data.raw_exo")),
        truth=Path(get(params, "data.truth")),
        seed=int(get(params, "seed")),
    )
    print(" ".join(f"{k}={v}" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
