"""The session report: one self-contained HTML page of a session's QA and timing."""
