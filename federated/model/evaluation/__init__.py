"""Scores of driver models: rollouts, sampled rollouts, RMSE, uncertainty, novelty."""
