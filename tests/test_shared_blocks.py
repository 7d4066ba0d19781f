"""Blocks that every script carries must stay byte-identical between the scripts (STYLE.md)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV_SETUP_FILES = [
    "collect_demos.py",
    "bc_pretrain.py",
    "sparse_dice_rl.py",
    "hire_dice_rl.py",
    "gcr_dice_rl.py",
]


def marked_block(text, name):
    """The text between `# ==== {name} ====` and `# ==== END {name} ====` (exactly one such block)."""
    pattern = rf"^# ==== {re.escape(name)} ====\n(.*?)^# ==== END {re.escape(name)} ====$"
    blocks = re.findall(pattern, text, flags=re.S | re.M)
    if len(blocks) != 1:
        raise AssertionError(f"expected one '{name}' block, found {len(blocks)}")
    return blocks[0]


def test_marked_block_extraction_detects_drift():
    a = "x = 1\n# ==== ENV SETUP ====\ndef f():\n    return 1\n# ==== END ENV SETUP ====\n"
    assert marked_block(a, "ENV SETUP") == "def f():\n    return 1\n"
    assert marked_block(a, "ENV SETUP") != marked_block(a.replace("return 1", "return 2"), "ENV SETUP")
    with pytest.raises(AssertionError, match="found 0"):
        marked_block("no block here\n", "ENV SETUP")


def test_env_setup_block_is_identical_everywhere():
    present = [f for f in ENV_SETUP_FILES if (ROOT / f).exists()]
    assert "collect_demos.py" in present
    reference = marked_block((ROOT / "collect_demos.py").read_text(), "ENV SETUP")
    assert "class RobosuiteEnv" in reference and "def make_env" in reference
    for name in present[1:]:
        assert marked_block((ROOT / name).read_text(), "ENV SETUP") == reference, f"{name}: ENV SETUP drifted"


BASE_POLICY_FILES = ["bc_pretrain.py", "sparse_dice_rl.py", "hire_dice_rl.py", "gcr_dice_rl.py"]


def test_base_policy_block_is_identical_everywhere():
    present = [f for f in BASE_POLICY_FILES if (ROOT / f).exists()]
    assert "bc_pretrain.py" in present
    reference = marked_block((ROOT / "bc_pretrain.py").read_text(), "BASE POLICY")
    assert "class BasePolicy" in reference and "def load_base_policy" in reference
    for name in present[1:]:
        assert marked_block((ROOT / name).read_text(), "BASE POLICY") == reference, (
            f"{name}: BASE POLICY drifted"
        )
