"""The size of the top-level scripts, as the README's "Reading the code" quotes it.

    python tools/code_size.py

Per script: its lines (`wc -l`), its longest function (an AST pass over every def, methods included) and,
for the RL scripts, the lines of `diff sparse_dice_rl.py SCRIPT` (`grep -c '^[<>]'`), which the design asks
to be mostly the reward recipe.
"""

import ast
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("sparse_dice_rl.py", "hire_dice_rl.py", "gcr_dice_rl.py", "topreward_dice_rl.py",
           "robometer_dice_rl.py", "bc_pretrain.py", "collect_demos.py", "real_yam.py")  # fmt: skip


def longest_function(text):
    """(name, lines) of the longest function or method of a module's source."""
    defs = [n for n in ast.walk(ast.parse(text)) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    best = max(defs, key=lambda n: n.end_lineno - n.lineno + 1)
    return best.name, best.end_lineno - best.lineno + 1


def diff_lines(a, b):
    """Lines that `diff a b` prints as removed or added (its `<` and `>` lines)."""
    out = subprocess.run(["diff", str(a), str(b)], capture_output=True, text=True).stdout
    return sum(line.startswith(("<", ">")) for line in out.splitlines())


def main():
    print(f"{'script':24} {'lines':>6}  {'longest function':32} {'diff vs sparse':>14}")
    for name in SCRIPTS:
        text = (ROOT / name).read_text()
        fn, n = longest_function(text)
        rl = name.endswith("_dice_rl.py") and name != "sparse_dice_rl.py"
        shown = str(diff_lines(ROOT / "sparse_dice_rl.py", ROOT / name)) if rl else ""
        print(f"{name:24} {len(text.splitlines()):>6}  {f'{fn} ({n})':32} {shown:>14}")


if __name__ == "__main__":
    main()
