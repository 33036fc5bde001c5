"""Experiment configs: the TOML tables, parsed and validated into frozen dataclasses."""
