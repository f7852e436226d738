"""Calibration wizard for the spool modules (issue 7)."""
