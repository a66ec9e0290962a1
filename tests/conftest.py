import uuid

import pytest
import torch
from helpers import oscillation

torch.set_num_threads(1)


@pytest.fixture
def make_oscillation():
    return oscillation


@pytest.fixture(scope="module")
def pylsl():
    """pylsl, if a stream published here can be resolved here (skip otherwise)."""
    pylsl = pytest.importorskip("pylsl")
    try:
        pylsl.util.set_config_content("[log]\nlevel = -3\n")  # quiet liblsl in this process
    except Exception:  # noqa: BLE001 (older liblsl)
        pass
    name = f"probe_{uuid.uuid4().hex}"
    outlet = pylsl.StreamOutlet(pylsl.StreamInfo(name, "Probe", 1, 0, pylsl.cf_float32, name))
    if not pylsl.resolve_byprop("name", name, 1, 5.0):
        pytest.skip("LSL streams cannot be resolved on this machine")
    del outlet
    return pylsl
