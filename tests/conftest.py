"""Shared test helpers: the model tests' masks and step loop, the env tests' vehicle placement."""

import os

# The suite runs every model eagerly, as train.py --eager does (train.py compiles IntNet and MAGIC by default,
# and a cold compile costs minutes per shape): PyTorch's own switch, read when torch is imported, and
# inherited by the train.py / evaluate.py subprocesses. The compile tests (test_train.py) remove it again.
os.environ["TORCH_COMPILE_DISABLE"] = "1"

import pytest  # noqa: E402
import torch  # noqa: E402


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


def place(core, vehicle, lane_index, x, speed):
    """Put a highway-env vehicle at longitudinal x of a lane, aligned with it, driving (and targeting) `speed`."""
    lane = core.road.network.get_lane(lane_index)
    vehicle.position, vehicle.heading, vehicle.speed = lane.position(x, 0.0), lane.heading_at(x), speed
    vehicle.lane_index = vehicle.target_lane_index = lane_index
    vehicle.lane = lane
    if hasattr(vehicle, "speed_index"):  # a CAV (MDPVehicle): its target is one of the 3 target speeds
        vehicle.speed_index = vehicle.speed_to_index(speed)
        vehicle.target_speed = vehicle.index_to_speed(vehicle.speed_index)
    else:
        vehicle.target_speed = speed
