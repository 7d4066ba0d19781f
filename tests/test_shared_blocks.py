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
    "topreward_dice_rl.py",
    "robometer_dice_rl.py",
]
BASE_POLICY_FILES = [
    "bc_pretrain.py",
    "sparse_dice_rl.py",
    "hire_dice_rl.py",
    "gcr_dice_rl.py",
    "topreward_dice_rl.py",
    "robometer_dice_rl.py",
    "real_yam.py",
]
DICE_RL_FILES = [
    "sparse_dice_rl.py",
    "hire_dice_rl.py",
    "gcr_dice_rl.py",
    "topreward_dice_rl.py",
    "robometer_dice_rl.py",
    "real_yam.py",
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


@pytest.mark.parametrize(
    "block, files, must_define",
    [
        ("ENV SETUP", ENV_SETUP_FILES, ("class RobosuiteEnv", "def make_env", "def run_episodes")),
        ("BASE POLICY", BASE_POLICY_FILES, ("class BasePolicy", "def load_base_policy")),
        ("DICE-RL", DICE_RL_FILES, ("class ResidualActor", "class EnsembleCritic", "class ChunkReplay")),
        ("DICE-RL UPDATES", DICE_RL_FILES, ("def critic_loss", "def actor_loss", "class Learner")),
        ("HIRE POTENTIAL", ["hire_dice_rl.py", "real_yam.py"], ("def shaped_reward", "def hire_potential")),
        (
            "FROZEN ENCODERS",
            ["hire_dice_rl.py", "real_yam.py"],
            ("class HubPatchEncoder", "def load_encoder"),
        ),
    ],
)
def test_shared_block_is_identical_everywhere(block, files, must_define):
    present = [f for f in files if (ROOT / f).exists()]
    assert present[0] == files[0], f"{files[0]} (the block's home) is missing"
    reference = marked_block((ROOT / files[0]).read_text(), block)
    assert all(name in reference for name in must_define)
    for name in present[1:]:
        assert marked_block((ROOT / name).read_text(), block) == reference, f"{name}: {block} drifted"


RL_SCRIPTS = ["sparse_dice_rl.py"] + sorted(
    p.name for p in ROOT.glob("*_dice_rl.py") if p.name != "sparse_dice_rl.py"
)  # every recipe script; tools/sync_blocks.py rebuilds them from sparse_dice_rl.py


def outside_reward_recipe(text):
    """The script without its module docstring and its three variant blocks (imports, args, recipe)."""
    text = re.sub(r'\A""".*?"""\n', "", text, count=1, flags=re.S)
    for name in ("REWARD RECIPE IMPORTS", "REWARD RECIPE ARGS", "REWARD RECIPE"):
        pattern = rf"^( *)# ==== {name}: [^\n]+ ====\n.*?^\1# ==== END {name} ====\n"
        text, n = re.subn(pattern, f"<{name}>\n", text, flags=re.S | re.M)
        assert n == 1, f"expected one '{name}' block, found {n}"
    return text


def test_outside_reward_recipe_detects_drift():
    a = '"""doc a"""\n# ==== REWARD RECIPE IMPORTS: a ====\nimport m\n# ==== END REWARD RECIPE IMPORTS ====\n'
    a += "x = 1\n    # ==== REWARD RECIPE ARGS: a ====\n    k: int = 1\n    # ==== END REWARD RECIPE ARGS ====\n"
    a += "# ==== REWARD RECIPE: a ====\nr = 0\n# ==== END REWARD RECIPE ====\ny = 2\n"
    b = (
        a.replace("doc a", "doc b")
        .replace("r = 0", "r = 1")
        .replace("import m", "import n")
        .replace("k: int = 1", "q: int = 2")
    )
    assert outside_reward_recipe(a) == outside_reward_recipe(b)
    assert outside_reward_recipe(a) != outside_reward_recipe(b.replace("y = 2", "y = 3"))


@pytest.mark.parametrize("name", RL_SCRIPTS[1:])
def test_rl_scripts_differ_only_in_the_reward_recipe(name):
    if not (ROOT / name).exists():
        pytest.skip(f"{name} not written yet")
    reference = outside_reward_recipe((ROOT / RL_SCRIPTS[0]).read_text())
    assert outside_reward_recipe((ROOT / name).read_text()) == reference, (
        f"{name} drifted from sparse_dice_rl.py"
    )
