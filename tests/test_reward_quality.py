"""benchmarks/reward_quality.py: its metrics on synthetic curves with known answers, the base-policy ResNet
patch encoder, and one tiny end-to-end run on lift."""

import csv
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reward_quality as rq  # noqa: E402


# ---------------------------------------------------------------- metrics
def test_average_ranks_share_ties():
    assert rq.average_ranks([10, 20, 20, 5]).tolist() == [2.0, 3.5, 3.5, 1.0]
    assert rq.average_ranks([7, 7, 7]).tolist() == [2.0, 2.0, 2.0]


def test_spearman_known_answers():
    t = np.arange(12)
    assert rq.spearman(np.exp(0.3 * t), t) == pytest.approx(1.0)  # any monotone potential: 1
    assert rq.spearman(-(t**3), t) == pytest.approx(-1.0)  # reversed: -1
    # ties by average ranks: ranks of y are 1.5, 1.5, 3.5, 3.5 -> rho = 4 / (sqrt(5) * 2)
    assert rq.spearman([0.1, 0.1, 0.9, 0.9], [1, 2, 3, 4]) == pytest.approx(2 / math.sqrt(5))
    # a non-monotone curve: ranks [1, 3, 2] against [1, 2, 3] -> 1 - 6 * 2 / (3 * 8) = 0.5
    assert rq.spearman([0.0, 2.0, 1.0], [0, 1, 2]) == pytest.approx(0.5)
    assert math.isnan(rq.spearman([3.0, 3.0, 3.0], [0, 1, 2]))  # constant: undefined
    assert math.isnan(rq.spearman([1.0], [0]))


def test_roc_auc_known_answers():
    rng = np.random.default_rng(0)
    same = rng.normal(size=50)
    assert rq.roc_auc(same, same) == pytest.approx(0.5)  # identical distributions: 0.5
    assert rq.roc_auc(np.full(5, 0.3), np.full(7, 0.3)) == pytest.approx(0.5)  # all tied
    assert rq.roc_auc([5.0, 6.0, 7.0], [1.0, 2.0]) == 1.0  # separated
    assert rq.roc_auc([1.0, 2.0], [5.0, 6.0, 7.0]) == 0.0  # separated the wrong way
    # pairs (2>1) 1, (2=2) 0.5, (3>1) 1, (3>2) 1 -> 3.5 / 4
    assert rq.roc_auc([2.0, 3.0], [1.0, 2.0]) == pytest.approx(0.875)


def test_trap_count_constructed_case():
    success = [np.array([0.0, 1.0, 2.0]), np.array([1.0, 3.0, 4.0])]  # all frames: median 1.5
    failure = [np.array([0.0, 1.4, 1.5, 1.6]), np.array([5.0, -1.0])]  # strictly above 1.5: 1.6 and 5.0
    assert rq.trap_count(success, failure) == (2, 6, 1.5)


def test_score_recipe_on_synthetic_curves():
    success = [np.linspace(0, 1, n) for n in (5, 8, 6)]
    failure = [np.full(10, 0.2), np.full(10, 0.9)]
    m = rq.score_recipe(success, failure)
    assert m["rho"] == pytest.approx(1.0) and m["rho_sd"] == pytest.approx(0.0) and m["rho_undefined"] == 0
    assert m["auc"] == pytest.approx(1.0)  # success terminal 1.0 > both failure terminals
    assert math.isnan(m["auc_policy"]) and m["policy_successes"] == 0
    with_policy = rq.score_recipe(success, failure, [np.array([0.0, 0.5]), np.array([0.3, 0.95])])
    assert with_policy["auc_policy"] == pytest.approx(0.75)  # 0.5: beats 0.2, not 0.9; 0.95 beats both
    assert with_policy["policy_successes"] == 2 and with_policy["traps"] == m["traps"]
    median = np.median(np.concatenate(success))
    assert m["traps"] == 10 * (0.2 > median) + 10 * (0.9 > median) and m["failure_frames"] == 20
    flat = rq.score_recipe([np.ones(4), np.linspace(1, 0, 4)], failure)
    assert flat["rho_undefined"] == 1 and flat["rho"] == pytest.approx(-1.0)


# ---------------------------------------------------------------- base_resnet
def test_base_resnet_tokens_are_the_trunks_feature_cells(trained):
    import hire_dice_rl
    import sparse_dice_rl

    path, _ = trained
    policy, _ = sparse_dice_rl.load_base_policy(str(path))
    enc = hire_dice_rl.BaseResNetPatches(policy, 1)
    rgb = torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8)
    tokens = enc.encode(rgb)
    camera = policy.encoders[1].eval()  # its evaluation (central) crop and [-1, 1], then its ResNet trunk
    fmap = camera.backbone(camera.preprocess(rgb.permute(0, 3, 1, 2).float()))  # [B, C, h, w]
    assert (
        tokens.shape
        == (3, fmap.shape[2] * fmap.shape[3], fmap.shape[1])
        == (3, enc.num_patches, enc.embed_dim)
    )
    assert torch.allclose(tokens, fmap.flatten(2).transpose(1, 2), atol=1e-5)
    both = rq.StateEncoder("base_resnet", None, policy, 2, 2, torch.device("cpu"))
    x = both(torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8))
    assert x.shape == (3, 2 * enc.num_patches * enc.embed_dim) and x.dtype == torch.bfloat16
    sim_self = (x.float() * x.float()).sum(1)  # flatten_features: sim(s, s) = 1
    assert torch.allclose(sim_self, torch.ones(3), atol=1e-2)


# ---------------------------------------------------------------- end to end
def test_end_to_end_on_lift(lift_file, trained, short_lift, tmp_path, capsys):
    path, _ = trained
    args = rq.Args(
        task="lift",
        base_policy=str(path),
        dataset=str(lift_file),
        data_dir=str(tmp_path / "data"),
        output_dir=str(tmp_path / "out"),
        successes=2,
        failures=2,
        neg_failures=1,
        num_envs=1,
        encoder="base_resnet",
        gcr_pretrain_steps=2,
        gcr_batch_size=2,
        gcr_width=8,
    )
    rows, curves, flags, out = rq.run(args)
    printed = capsys.readouterr().out
    assert "skipping topreward: no --vlm-model given" in printed
    assert "skipping robometer: no --robometer-url given" in printed
    assert "NOT a foundation model" in printed
    assert [r["recipe"] for r in rows] == ["hire (B- 1 failures)", "positive-only", "raw-similarity", "gcr"]
    assert flags == ["demo", "demo", "failure", "failure"]  # a 3-step policy never succeeds
    for r in rows:
        assert -1.0 <= r["rho"] <= 1.0 and 0.0 <= r["auc"] <= 1.0, r
        assert math.isnan(r["auc_policy"]) and r["policy_successes"] == 0, r
        assert 0 <= r["traps"] <= r["failure_frames"] and r["failure_frames"] > 0, r
    for name, cs in curves.items():  # one value per chunk-boundary frame, all finite
        assert len(cs) == 4 and all(np.isfinite(c).all() and len(c) >= 2 for c in cs), name
        assert all(len(c) == 6 for c in cs[2:]), name  # a 40-step failure: frames at t = 0, 8, ..., 40
    with open(out / "table.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["recipe"] for r in table] == [r["recipe"] for r in rows]
    assert float(table[0]["auc"]) == pytest.approx(rows[0]["auc"])
    assert set(rq.COLUMNS) <= set(table[0]) and table[0]["policy_successes"] == "0"
    assert (out / "table.md").read_text().count("\n| ") == len(rows) + 1  # header row + one per recipe
    assert (out / "curves.png").stat().st_size > 1000
    # made once: a second run reuses the saved episodes (and scores them the same)
    again, _, _, _ = rq.run(dict_replace(args, recipes=("raw-similarity",)))
    assert "reusing" in capsys.readouterr().out
    assert again[0]["auc"] == pytest.approx(rows[2]["auc"]) and again[0]["rho"] == pytest.approx(
        rows[2]["rho"]
    )


def dict_replace(args, **changes):
    import dataclasses

    return dataclasses.replace(args, **changes)


def test_bad_input_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit):
        rq.main(["--task", "lift", "--base-policy", str(tmp_path / "none.pt"), "--data-dir", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: no base policy at"), err
