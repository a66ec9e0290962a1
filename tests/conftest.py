import pytest
import torch
from helpers import oscillation

torch.set_num_threads(1)


@pytest.fixture
def make_oscillation():
    return oscillation
