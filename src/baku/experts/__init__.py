"""RL experts for suites without scripted ones (DMC): a compact n-step DDPG (``agent``), its replay
(``replay``) and the resumable per-task trainer behind ``baku experts dmc`` (``train``)."""
