"""The synthetic cohort: healthy GaitPrint-like trials and stroke exoskeleton logs in the real raw formats.

Public API: :func:`simulate_cohort` (the ``simulate`` stage calls it with the ``simulate:`` section
of params.yaml). The physics lives in private pure modules: ``_profile`` (Fourier fits of the real
excerpt), ``_timing`` (cycle durations, phase), ``_track`` (200 m track, walkway), ``_pattern``
(thigh angles over the cycle), ``_kinematics`` (segment kinematics → specific force and angular
velocity), ``_trial`` (hip trajectory + thigh truth), ``_sensor`` (impacts, wobble, mounting,
noise, bias), ``_fsr`` (heel FSR counts), ``_healthy`` / ``_stroke`` (the two cohorts) and
``_writers`` (CSV/parquet/JSON). ``python -m gaittools.simulate.report`` prints the realism figures.
"""

from gaittools.simulate._cohort import gaitprint_stem, healthy_ids, simulate_cohort
from gaittools.simulate._stroke import PAPER_PARTICIPANTS

__all__ = ["PAPER_PARTICIPANTS", "gaitprint_stem", "healthy_ids", "simulate_cohort"]
