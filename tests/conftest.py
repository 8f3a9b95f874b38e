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


def run_steps(model, obs, comm_mask, active, draws=None, greedy=False, state=None):
    """T steps; obs (B, T, N, O), comm_mask (B, T, N, N), active (B, T, N) -> list of StepOutput."""
    B, T, N, _ = obs.shape
    state = model.initial_state(B, N) if state is None else state
    outs = []
    for t in range(T):
        out, state = model(obs[:, t], state, comm_mask[:, t], active[:, t],
                           draws=None if draws is None else draws[t], greedy=greedy)
        outs.append(out)
    return outs
