"""Recorded car following: importers, cleaning, headway settings and Eq. 1-2 calibration."""
