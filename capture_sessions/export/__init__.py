"""Export of recorded sessions to the layouts RS-correction training code reads."""
