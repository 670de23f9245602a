from pathlib import Path

from _helpers import run_cli
from slicecli.retrieval.simulate import simulate

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def test_simulated_embeddings_hit_the_target_r1(tmp_path, capsys):
    res = simulate(SAMPLE, "SynthB", "same_area_test", tmp_path / "emb", target_r1=0.5, seed=1)
    assert abs(res["r1"] - 0.5) <= 1 / 12 + 1e-9  # 12 queries: within one query
    out = tmp_path / "ret.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", SAMPLE, "--city", "SynthB", "--split", "same_area_test",
                           "--encoder", "precomputed", "--weights", tmp_path / "emb", "--topk", 3, "--out", out)
    assert code == 0, err
    import json

    m = json.loads((tmp_path / "ret.metrics.json").read_text())
    assert abs(m["R@1"] / 100 - res["r1"]) < 1e-9
