"""How an episode's per-step success flags become its result: the two success rules.

Meta-World's ``info["success"]`` is a threshold recomputed every step (not sticky): an
object can reach the goal and be pushed off it again. With ``s_t`` the flag after env
step ``t`` (``t = 1 .. H``, the task's horizon; the reset observation has no flag):

- ``any``: success iff ``s_t`` for some ``t <= H``, and the episode ends at the first such
  step (its length is that ``t``). Meta-World's own ``evaluation.py`` does this
  (``terminate_on_success``); it is the more lenient rule.
- ``last``: success iff ``s_H``, the flag at the final step of the full horizon; every
  episode runs all ``H`` steps. The authors' ``eval.py`` does this: it steps until
  ``time_step.last()`` (``episode_step == max_episode_len``) and appends
  ``observation["goal_achieved"]`` (= ``info["success"]``) of that last step.

Running to the horizon observes every flag, so an episode under ``last`` yields both
results from one rollout: ``success_any`` is what ``any`` decides for that trajectory, and
``first_success`` the length it would have stopped at (the steps up to the first success do not
depend on the rule; a separate ``any`` run may still differ a little: other episodes share the
policy's batches, and sampling heads draw other random numbers). Under ``any`` the flags
after the first success are never observed: ``success_last`` is known only for episodes
that never succeeded (then it is False) and None otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

RULES = ("any", "last")
RULE_TEXT = {"any": "success at any step, episode ends there",
             "last": "success at the final step of the full horizon"}


@dataclass
class EpisodeOutcome:
    """Per-step flags of one episode folded into both rules' results (see the module docstring)."""

    rule: str
    horizon: int
    t: int = 0
    """Env steps recorded so far."""
    first_success: int | None = None
    """The first step whose flag was set (1-based), or None."""
    last_flag: bool = False
    """The flag of step ``t``."""

    def __post_init__(self):
        if self.rule not in RULES:
            raise ValueError(f"success rule {self.rule!r}: choose one of {RULES}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")

    def record(self, success: bool) -> None:
        """The flag after one more env step (never the reset observation)."""
        if self.done:
            raise RuntimeError(f"episode already over after {self.t} steps (rule {self.rule}, horizon {self.horizon})")
        self.t += 1
        self.last_flag = bool(success)
        if success and self.first_success is None:
            self.first_success = self.t

    @property
    def done(self) -> bool:
        """True once the rule needs no more steps."""
        return self.t >= self.horizon or (self.rule == "any" and self.first_success is not None)

    @property
    def success_any(self) -> bool:
        return self.first_success is not None

    @property
    def success_last(self) -> bool | None:
        """The flag at step ``horizon``; None while unknown (``any`` stopped early, or not done)."""
        return self.last_flag if self.t >= self.horizon else None

    @property
    def success(self) -> bool:
        """The result under ``rule`` (meaningful once ``done``)."""
        return self.success_any if self.rule == "any" else bool(self.success_last)

    def row(self) -> dict:
        """The per-episode fields of the report."""
        return {"success": self.success, "success_any": self.success_any, "success_last": self.success_last,
                "first_success": self.first_success, "length": self.t}


def rule_summaries(rows: list[dict], rule: str, summarize) -> dict[str, dict]:
    """{rule: summarize(outcomes)}: ``any`` always, ``last`` too when ``rule`` ran every episode to its horizon."""
    out = {"any": summarize([r["success_any"] for r in rows])}
    if rule == "last":
        out["last"] = summarize([bool(r["success_last"]) for r in rows])
    return out
