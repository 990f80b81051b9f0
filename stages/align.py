"""Stage ``align``: the reference basis (healthy training data) and one R per stroke participant.

Reads ``data.interim_nonan`` and ``data.interim_exo``; writes ``align.output``
(data/processed/alignment.json). All logic is in :mod:`gaittools.align`.
"""

from __future__ import annotations

import sys

import pandas as pd

from gaittools.align import alignment_document
from gaittools._atomic import write_json
from gaittools.params import load_params


def main(argv: list[str]) -> int:
    params = load_params(argv[1] if len(argv) > 1 else "params.yaml")
    nonan = pd.read_parquet(params["data"]["interim_nonan"])
    exo = pd.read_parquet(params["data"]["interim_exo"])
    doc = alignment_document(nonan, exo, params["align"])
    write_json(params["align"]["output"], doc)
    for pid, entry in doc["participants"].items():
        print(f"{pid}: side {entry['side']}, rotation {entry['rotation_angle_deg']:.1f} deg, "
              f"pitch check {entry['pitch_corr']}, signs agree {entry['signs_agree']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
