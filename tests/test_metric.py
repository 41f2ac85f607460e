"""One metric name everywhere (``baku.suites.metric.Metric``), with the two spellings results files have always
had: results written before (and after) read the same."""

from __future__ import annotations

import json

import pytest

from baku.suites.metric import Metric


def test_both_spellings_and_a_missing_name_read_as_the_same_metric():
    assert Metric.of("return") is Metric.of("normalized_return") is Metric.NORMALIZED_RETURN
    assert Metric.of("success") is Metric.of(None) is Metric.SUCCESS
    assert Metric.NORMALIZED_RETURN.setting == "return" and Metric.SUCCESS.setting == "success"
    assert Metric.NORMALIZED_RETURN.returns and not Metric.SUCCESS.returns
    with pytest.raises(ValueError):
        Metric.of("reward")


def test_files_keep_their_field_values():
    """A results file names the metric as it always has: ``normalized_return`` at the top, ``return`` in its
    settings, plain strings in JSON."""
    from baku.eval.report import collate

    settings = {"suite": "dmc", "tasks": ["t"], "instructions": {"t": "t"}, "horizons": {"t": 2}, "episodes": 2,
                "success": "any", "render": "fast", "image_size": 0, "seed_offset": 0, "ensemble": "exp",
                "metric": Metric.NORMALIZED_RETURN.setting, "return_scale": 10.0}
    rows = [{"episode": k, "seed": k, "success": False, "success_any": False, "success_last": False, "length": 2,
             "return": 5.0 + k} for k in range(2)]
    res = json.loads(json.dumps(collate({}, settings, {"t": rows}, {})))
    assert res["metric"] == "normalized_return" and res["settings"]["metric"] == "return"
    assert res["mean"]["rate"] == pytest.approx(0.55) and res["by_rule"] is None
    assert type(collate({}, settings, {"t": rows}, {})["metric"]) is str
