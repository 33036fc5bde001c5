"""Datasets: the (vehicle, scenario) pairs of an experiment, generated through SUMO and written."""
