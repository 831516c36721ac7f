import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
YCB_DIR = ROOT.parent / "shared" / "ycb" / "models"
PANDA_REF = ROOT.parent / "shared" / "panda_reference" / "panda_kinematic_tree.xml"


@pytest.fixture(scope="session")
def ycb_dir():
    if not YCB_DIR.is_dir():
        pytest.skip("../shared/ycb/models not present")
    return YCB_DIR


@pytest.fixture(scope="session")
def panda_ref():
    if not PANDA_REF.exists():
        pytest.skip("../shared/panda_reference not present")
    return PANDA_REF
