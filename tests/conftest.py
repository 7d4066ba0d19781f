import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def lift_file(tmp_path_factory):
    """Two scripted lift demos at 32 px with fast rendering (one in mask/train, one in mask/valid)."""
    from collect_demos import Args, collect

    out = tmp_path_factory.mktemp("data") / "lift.hdf5"
    collect(
        Args(task="lift", num_demos=2, image_size=32, fast_render=True, output=str(out), valid_fraction=0.5)
    )
    return out
