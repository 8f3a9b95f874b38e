"""Shared test helpers of the model tests."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The models' tensors are tiny: intra-op threads only add overhead (3x slower on a busy 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def full_range(B, N):
    """Every pair within comm range (diagonal False, as env.comm_mask)."""
    return ~torch.eye(N, dtype=torch.bool).expand(B, N, N).clone()
