import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Small tensors: one intra-op thread is fastest and keeps timings stable on 2 cores."""
    torch.set_num_threads(1)
