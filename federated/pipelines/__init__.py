"""The pipelines the CLI runs: ``train`` (make train) and ``replay`` (make replay)."""
