"""The driver model: feature presets, the GP, the model record and its files, Algorithm 2 training, rollout and offline scoring."""
