"""Reporting: report.md from the results folder (``document``, its sections), and the figures."""
