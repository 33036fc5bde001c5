"""The driver-model kinds: the GP driver model, its law prior mean, the calibrated laws."""
