"""Regenerate the byte-identical copies from their home files (what tests/test_shared_blocks.py checks).

    python tools/sync_blocks.py            # rewrite the copies, print what changed
    python tools/sync_blocks.py --check    # exit 1 and name the files that drifted, write nothing

Edit shared code in its home only, then run this:
- every RL script `*_dice_rl.py` other than sparse_dice_rl.py is sparse_dice_rl.py with its own module
  docstring and its own three variant blocks: `# ==== REWARD RECIPE IMPORTS: name ====` (after the shared
  imports), `# ==== REWARD RECIPE ARGS: name ====` (the last fields of Args) and
  `# ==== REWARD RECIPE: name ====`;
- each marked block in BLOCKS is copied from its home (first file) into the other files that carry it.
"""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEMPLATE = "sparse_dice_rl.py"
BLOCKS = {  # block name -> files carrying it, home first
    "ENV SETUP": ["sparse_dice_rl.py", "collect_demos.py", "bc_pretrain.py"],
    "BASE POLICY": ["sparse_dice_rl.py", "bc_pretrain.py", "real_yam.py"],
    "DICE-RL": ["sparse_dice_rl.py", "real_yam.py"],
    "DICE-RL UPDATES": ["sparse_dice_rl.py", "real_yam.py"],
    "HIRE POTENTIAL": ["hire_dice_rl.py", "real_yam.py"],
    "FROZEN ENCODERS": ["hire_dice_rl.py", "real_yam.py"],
}
DOCSTRING = re.compile(r'\A""".*?"""\n', re.S)


def variant_block(name):
    """Pattern of one variant block (REWARD RECIPE IMPORTS / ARGS / plain), indentation included."""
    return re.compile(rf"^( *)# ==== {name}: [^\n]+ ====\n.*?^\1# ==== END {name} ====\n", re.S | re.M)


def shared_block(name):
    """Pattern of one shared block: marker line, body, end marker."""
    return re.compile(rf"^# ==== {re.escape(name)} ====\n.*?^# ==== END {re.escape(name)} ====$", re.S | re.M)


def one(pattern, text, what):
    found = pattern.findall(text) if pattern.groups == 0 else [m.group(0) for m in pattern.finditer(text)]
    if len(found) != 1:
        raise SystemExit(f"{what}: expected one block, found {len(found)}")
    return found[0]


def rebuild_rl_script(template, own, name):
    """The template with `own`'s docstring and recipe blocks put in place of the template's."""
    out = DOCSTRING.sub(lambda _: one(DOCSTRING, own, f"{name} docstring"), template, count=1)
    for block in ("REWARD RECIPE IMPORTS", "REWARD RECIPE ARGS", "REWARD RECIPE"):
        pattern = variant_block(block)
        mine = one(pattern, own, f"{name}: {block}")
        out = pattern.sub(lambda _: mine, out, count=1)
    return out


def expected_files():
    """{path: text it should have} for every copy."""
    texts = {p.name: p.read_text() for p in ROOT.glob("*.py")}
    want = {}
    for name in sorted(texts):
        if name.endswith("_dice_rl.py") and name != TEMPLATE:
            want[name] = rebuild_rl_script(texts[TEMPLATE], texts[name], name)
    current = {**texts, **want}
    rl_scripts = [n for n in sorted(texts) if n.endswith("_dice_rl.py")]
    for block, files in BLOCKS.items():
        home, *copies = files
        if home not in current or not block_present(current[home], block):
            continue
        carriers = copies + [n for n in rl_scripts if n not in files and block_present(current[n], block)]
        ref = one(shared_block(block), current[home], f"{home}: {block}")
        for name in carriers:
            if name in current:
                current[name] = shared_block(block).sub(lambda _: ref, current[name], count=1)
                want[name] = current[name]
    return {n: t for n, t in want.items() if t != texts[n]}


def block_present(text, block):
    return bool(shared_block(block).search(text))


if __name__ == "__main__":
    changed = expected_files()
    if "--check" in sys.argv[1:]:
        for name in changed:
            print(f"{name} drifted from its home file(s)")
        sys.exit(1 if changed else 0)
    for name, text in changed.items():
        (ROOT / name).write_text(text)
        print(f"rewrote {name}")
    if not changed:
        print("all copies are in sync")
