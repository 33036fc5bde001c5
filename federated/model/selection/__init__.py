"""Choices made on training data only: the residual scale c_r, post-hoc recalibration of the predictive."""
