"""Closed-loop replay: the learned controller, replay runs in SUMO, their safety metrics, the ``[replay]`` table."""
