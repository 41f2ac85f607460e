"""benchmarks/model_step.py: variants are parsed as overrides, each builds its own model, turns alternate."""

import argparse

import pytest


def test_variant_parsing(import_benchmark):
    bench = import_benchmark("model_step")
    assert bench.parse_variant("w32 mlp=model.encoder_width=32 model.trunk=mlp") == (
        "w32 mlp", ["model.encoder_width=32", "model.trunk=mlp"])
    assert bench.parse_variant("base=") == ("base", [])
    with pytest.raises(SystemExit, match="NAME=OVERRIDES"):
        bench.parse_variant("model.trunk")


def test_each_variant_runs_its_own_model(import_benchmark):
    bench = import_benchmark("model_step")
    args = argparse.Namespace(config="metaworld", steps=1, rounds=2, threads=1, batch=4,
                              variant=["w16=model.encoder_width=16 model.n_layer=1",
                                       "w16 mlp=model.encoder_width=16 model.n_layer=1 model.trunk=mlp"])
    res = bench.run(args)
    gpt, mlp = res["rows"]
    assert [r["variant"] for r in res["rows"]] == ["w16", "w16 mlp"]
    assert mlp["overrides"][-1] == "model.trunk=mlp"
    # the MLP trunk is a different network: fewer FLOPs than one transformer layer over the tokens
    assert 0 < mlp["gflop_per_sample"] < gpt["gflop_per_sample"]
    assert gpt["speed_vs_w16"] == 1.0 and len(mlp["per_round_samples_per_s"]) == 2
