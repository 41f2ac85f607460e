"""Experts that make demonstrations where a suite has none of its own.

- DMC: RL experts, a compact n-step DDPG (``agent``), its replay (``replay``) and the resumable per-task
  trainer behind ``baku experts dmc`` (``train``), and the checked expert files, including the actors that
  ship in ``dmc/`` (``expert_files``).
- LIBERO: a scripted planner that reads the task's BDDL goal (``libero_planner``), its skills (``libero_skills``:
  pick and place, push; ``libero_articulation``: drawers and knobs) and the privileged scene it reads
  (``libero_scene``); ``baku collect libero`` runs it.
"""
