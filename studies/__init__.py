"""One-off studies: the measurements that chose a shipped default, kept runnable but outside the
pipeline (``make train`` never imports them; nothing in ``sim`` or ``federated`` does).

- :mod:`studies.calibration_variants`: ``python -m studies.calibration_variants CONFIG``, the
  Eq. 1-2 fitting variants of a ``[recorded]`` experiment compared by leave-one-training-file-out
  (chose lag, whole segments, gap weight 0.1).
- :mod:`studies.response_delay`: ``python -m studies.response_delay CONFIG``, a dead time before the
  actuator lag as a candidate of the calibrated law, by leave-one-training-file-out.
- :mod:`studies.setting_effect`: ``python -m studies.setting_effect CONFIG``, what a headway setting
  scales in ``calibrated_setting``'s law (the whole desired distance or the time gap), and the one
  law of every setting, on held-out-setting and own-setting training folds.
- :mod:`studies.variance_folds`: ``python -m studies.variance_folds CONFIG``, the physics-mean
  GP's two predictive variances scored on training-file folds (``[model] residual_variance``).
- :mod:`studies.trained`: what the fold studies read (the trained experiment of their one CLI
  argument, its calibrated laws) and their ``main``.
"""
