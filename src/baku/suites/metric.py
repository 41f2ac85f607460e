"""How evaluation scores a suite's episodes: one name per metric for the whole of baku.

A suite declares its metric (``Suite.metric``); evaluation, its reports, ``baku compare``, ``baku ablate`` and
``baku reproduce`` ask ``Metric.of(...)`` of what they read instead of comparing strings. The files keep the two
spellings they have always had, so that results written by earlier versions still read and new ones are
byte-identical to theirs:

- ``results.json`` ``"metric"`` (and the tables built from it): the member's value, ``success`` or
  ``normalized_return``;
- ``results.json`` ``"settings"."metric"`` (the evaluation plan): ``Metric.setting``, ``success`` or
  ``return``.

This module imports nothing of baku: suites, evaluation and the experiment drivers all stand on it.
"""

from __future__ import annotations

import enum


class Metric(enum.StrEnum):
    SUCCESS = "success"
    """The fraction of episodes the suite's success rule calls a success (``baku.eval.outcome``), with a
    Wilson interval."""
    NORMALIZED_RETURN = "normalized_return"
    """The mean over episodes of the return (the sum of ``info["reward"]`` over the full horizon) divided by
    ``Suite.return_scale``, with a Student-t interval; no success rule (DMC)."""

    @property
    def setting(self) -> str:
        """The name an evaluation's settings record (``results.json`` ``settings.metric``)."""
        return _SETTING[self]

    @property
    def returns(self) -> bool:
        """Whether episodes are scored by their return (and so run their full horizon)."""
        return self is Metric.NORMALIZED_RETURN

    @classmethod
    def of(cls, name: str | None) -> Metric:
        """The metric a file or a suite names, in either spelling; None (results written before metrics were
        recorded) is success."""
        if name is None:
            return cls.SUCCESS
        if name in _BY_SETTING:
            return _BY_SETTING[name]
        return cls(name)


_SETTING = {Metric.SUCCESS: "success", Metric.NORMALIZED_RETURN: "return"}
_BY_SETTING = {v: k for k, v in _SETTING.items()}
