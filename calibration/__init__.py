"""Calibration wizard for the spool modules."""
