"""Capture sessions: plan the anchor timing, record RS/GS pairs, read and check sessions.

The public API; the modules behind it are ``timing`` (the anchor timing solver),
``format`` (the on-disk format, declared once), ``recorder`` (writing a session),
``store`` (list, open, verify, repair) and ``names`` (validation of on-disk names).
"""

from .format import PAIR_RECORD_FIELDS, PAIR_RECORD_KEYS, PairRecord, PairTiming, RecordField
from .names import BadNameError
from .recorder import DiskFullError, RecorderError, SessionRecorder
from .store import (
    SessionFormatError,
    SessionInUseError,
    SessionNotFoundError,
    SessionReader,
    SessionSummary,
    VerifyReport,
    list_sessions,
    open_session,
    repair,
    verify,
)
from .timing import InfeasiblePlanError, SessionTiming, TimingPlan, plan_timing

__all__ = [
    "PAIR_RECORD_FIELDS",
    "PAIR_RECORD_KEYS",
    "BadNameError",
    "DiskFullError",
    "InfeasiblePlanError",
    "PairRecord",
    "PairTiming",
    "RecordField",
    "RecorderError",
    "SessionFormatError",
    "SessionInUseError",
    "SessionNotFoundError",
    "SessionReader",
    "SessionRecorder",
    "SessionSummary",
    "SessionTiming",
    "TimingPlan",
    "VerifyReport",
    "list_sessions",
    "open_session",
    "plan_timing",
    "repair",
    "verify",
]
