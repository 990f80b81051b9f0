"""Readers of the raw formats of docs/formats.md: GaitPrint (Noraxon MR3) CSVs and exoskeleton logs.

Every reader returns SI units (m/s², rad/s, rad, s, m) and raises
:class:`~gaittools.io.errors.DataFormatError` naming the file and what was expected.
"""

from gaittools.io._columns import ColumnSpec, parse_column_name
from gaittools.io.errors import DataFormatError
from gaittools.io.exo import (
    ExoParticipant,
    ExoTrial,
    ExoWalkingTrial,
    read_exo_participant,
    read_exo_participants,
    read_exo_trial,
)
from gaittools.io.gaitprint import GaitPrintName, GaitPrintTrial, parse_gaitprint_name, read_gaitprint_trial

__all__ = [
    "ColumnSpec",
    "DataFormatError",
    "ExoParticipant",
    "ExoTrial",
    "ExoWalkingTrial",
    "GaitPrintName",
    "GaitPrintTrial",
    "parse_column_name",
    "parse_gaitprint_name",
    "read_exo_participant",
    "read_exo_participants",
    "read_exo_trial",
    "read_gaitprint_trial",
]
