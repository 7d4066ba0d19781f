"""Every RL script from its command line, as a user runs it (CleanRL tests its files this way): --help, one
tiny run that writes a checkpoint, and --evaluate of that checkpoint."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
# the tiny settings as flag, value pairs (kept two to a line by fmt: skip)
TINY = [
    "--task", "lift", "--num-envs", "1", "--num-eval-envs", "1", "--batch-size", "8",
    "--updates-per-iteration", "2", "--hidden-dim", "32", "--num-critics", "3", "--random-z-iterations", "2",
    "--eval-every", "0", "--eval-episodes", "0", "--log-every", "2", "--buffer-size", "1000",
    "--expert-share-iterations", "5", "--total-iterations", "4", "--threads", "1",
]  # fmt: skip
RECIPE_FLAGS = {  # each recipe's own flags for a run that needs no download, and one flag its --help lists
    "sparse_dice_rl.py": ([], "--overlap-env"),
    "hire_dice_rl.py": (["--encoder", "pixel_patches"], "--kappa-pos"),
    "gcr_dice_rl.py": (
        [
            "--reward-backbone",
            "resnet18",
            "--reward-width",
            "8",
            "--reward-batch-size",
            "4",
            "--reward-pretrain-steps",
            "2",
        ],
        "--reward-init",
    ),  # fmt: skip
}


def run(script, *flags, timeout=600):
    return subprocess.run(
        [sys.executable, str(ROOT / script), *flags],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


HELP_FLAG = {name: flag for name, (_, flag) in RECIPE_FLAGS.items()} | {
    # their tiny runs need a tiny VLM / a stub server: tests/test_topreward_dice_rl.py, test_robometer_dice_rl.py
    "topreward_dice_rl.py": "--vlm-model",
    "robometer_dice_rl.py": "--robometer-url",
}


def test_every_rl_script_is_covered():
    assert sorted(HELP_FLAG) == sorted(p.name for p in ROOT.glob("*_dice_rl.py"))


@pytest.mark.parametrize("script", sorted(HELP_FLAG))
def test_help_lists_the_backbone_and_the_recipe_flags(script):
    out = run(script, "--help")
    assert out.returncode == 0, out.stderr
    assert "--task" in out.stdout and "--total-iterations" in out.stdout and HELP_FLAG[script] in out.stdout


@pytest.mark.parametrize("script", sorted(RECIPE_FLAGS))
def test_tiny_run_then_evaluate_from_the_command_line(script, trained, tmp_path):
    out = tmp_path / "run.pt"
    flags, _ = RECIPE_FLAGS[script]
    train = run(script, *TINY, *flags, "--base-policy", str(trained[0]), "--output", str(out))
    assert train.returncode == 0, train.stdout[-2000:] + train.stderr[-2000:]
    ckpt = torch.load(out, weights_only=False)
    assert ckpt["iteration"] == 4 and ckpt["meta"]["script"] == script
    assert "iter 4" in train.stdout or "iteration 4" in train.stdout, train.stdout[-1000:]
    evaluate = run(script, "--task", "lift", "--evaluate", "--checkpoint", str(out), "--eval-episodes", "1",
                   "--num-eval-envs", "1", "--threads", "1")  # fmt: skip
    assert evaluate.returncode == 0, evaluate.stderr[-2000:]
    assert "success rate: " in evaluate.stdout
    assert "stages reached: grasp_cube " in evaluate.stdout, evaluate.stdout[-1000:]
