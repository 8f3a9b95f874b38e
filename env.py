"""The paper's three multi-agent LiDAR driving scenarios (highway, 4-way intersection, lane
merging) on highway-env 1.12.1, exposed as PettingZoo `ParallelEnv`s.

Reference: IntNet (RA-L 2025), Sec. III-D, Sec. IV and Table IV. The authors' modified
highway-env is not public, so this file *is* the definition of the scenarios. Each scenario is a
subclass of the matching highway-env environment (no copied highway-env code) that adds what
the paper needs and highway-env 1.12.1 lacks (see ../shared/REFERENCE.md):

- per-agent rewards, arrival and crash handling for every controlled vehicle (stock `highway-v0`
  and `merge-v0` only score the first controlled vehicle, `merge-v0` creates only one);
- destinations drawn from the seed, real arrival checks (stock intersection accepts any exit),
  arrived CAVs removed from the road;
- exactly the Table IV number of human-driven vehicles (HDVs), IDM/MOBIL, random speeds,
  positions and destinations, without leaking IDMVehicle class attributes between scenarios;
- a vectorised 64-ray, 80 m LiDAR in the agent's own frame (or highway-env's world frame);
- the 60 m communication-range mask `env.comm_mask` (DSRC, Sec. III-D).

Usage::

    env = make_env("intersection", n_cavs=4)
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
    print(env.episode_metrics)

Observation of agent i (float32 vector, layout in `observation_layout(scenario)`):
    [0 : 64]    LiDAR distance of rays 0..63, divided by 80 m (1.0 = nothing within range)
    [64 : 128]  LiDAR relative speed of the hit vehicle along each ray, divided by 80 (as
                highway-env normalises it; 1.0 when nothing is hit)
    [128]       own speed / max speed of the scenario's speed range
    [129]       cos of own heading (world frame)
    [130]       sin of own heading (world frame)
    [131]       remaining distance to the destination / initial distance (1 at start, 0 on arrival)
    then scenario features:
      highway:      [132] lane index / (lanes - 1)
      intersection: [132:135] one-hot of the planned turn (left, straight, right; exit offset 1, 2, 3)
      merge:        [132] 1.0 while on the ramp (lanes j-k, k-b, b-c[2]), else 0.0
    Ray k points at angle heading + k * 2*pi/64 (ray 0 along the agent's heading, counter-
    clockwise) with lidar_frame="ego"; at angle k * 2*pi/64 (ray 0 east) with "world".

Actions (all scenarios): 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER (highway-env's
DiscreteMetaAction; target speeds = 3 evenly spaced speeds over the scenario's speed range).

Scenario definition (`make_env(..., version=...)`, see VERSIONS). Table IV weights
w = [w_speed, w_col, w_arr, w_merge]; lmap(x, [a, b], [0, 1]) = (x - a) / (b - a).

version "v2" (default): highway-env 1.12.1's own reward function of the matching env, with Table
IV's weights in place of highway-env's; highway-env terms without a Table IV weight are off.
A CAV still driving earns
    highway:      lmap(w_speed * clip(lmap(v cos(heading), [20, 30], [0, 1]), 0, 1) + w_col * crashed,
                       [w_col, w_speed], [0, 1]) * on_road                          (HighwayEnv)
    intersection: (w_col * crashed + w_speed * clip(lmap(v, [7, 9], [0, 1]), 0, 1)) * on_road
                  (IntersectionEnv, not normalised: speed pays only from 7 m/s)
    merge:        lmap(w_speed * lmap(v, [20, 30], [0, 1]) + w_col * crashed + w_merge * r_merge,
                       [w_col + w_merge, max(w_speed, w_arr)], [0, 1])                 (MergeEnv)
and an arrived CAV earns r_arrived = (normalised) max(w_arr, w_speed) on its arrival step and on
every later step until the episode ends (IntersectionEnv replaces the reward by arrived_reward
while has_arrived holds; max(., w_speed) makes it the top reward where w_arr is smaller, as on the
highway, so arriving never costs reward). That is 1 in every scenario. A crash on the arrival
step counts as a crash. When every CAV has arrived nothing can change any more: the episode ends
early and the steps it skips (`infos[a]["tail_steps"]`, each worth `infos[a]["tail_reward"]` to
every CAV) count in `episode_metrics` as if they had been played; train.py adds their
discounted value to the returns.

version "v1" (the first scenario definition, kept so that runs trained with it can be
re-evaluated): r_i = w_speed * clip((v - v_min) / (v_max - v_min), 0, 1) + w_col * crashed
+ w_arr * arrived_now + w_merge * r_merge, over the scenario's speed range; an arrived CAV
earns nothing after its arrival step.

r_merge is highway-env MergeEnv's merging cost: the sum over vehicles on the merge lane
("b","c",2) of (target_speed - speed) / target_speed (the same for every agent).
The team reward is the mean over all N CAVs of r_i; it is in infos[agent]["team_reward"], and
every CAV's reward (arrived ones included) in infos[agent]["cav_rewards"]. The paper's game is
cooperative (Sec. III-D), so the trainer uses the team reward for IntNet; IC3Net's and MAGIC's
references use individual rewards.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from highway_env import utils
from highway_env.envs.common.action import MultiAgentAction
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

# --------------------------------------------------------------------------------------------
# Table IV, one entry per scenario. Every number the paper gives is here and nowhere else.
# --------------------------------------------------------------------------------------------
COMM_RANGE = 60.0  # [m] V2V range, DSRC (Sec. III-D)
LIDAR_RAYS = 64  # rays over 360 degrees (Sec. III-D)
LIDAR_RANGE = 80.0  # [m] (Sec. III-D)

SCENARIOS: dict[str, dict] = {
    "highway": dict(
        lanes=4,  # Table IV "Lanes Count"
        n_cavs=4,  # Table IV "N. Agents"
        n_hdvs=4,  # Table IV "N. HDVs"
        max_steps=40,  # Table IV "Max Steps" (one step = 1 s, policy frequency 1 Hz)
        speed_range=(20.0, 30.0),  # Table IV "Speed Range" [m/s]
        simulation_frequency=8,  # Table IV [Hz]
        reward_weights=(0.4, -5.0, 0.0, 0.0),  # [r_speed, r_col, r_arr, r_merge]
        reward_speed_range=(20.0, 30.0),  # v2 speed term: highway-env HighwayEnv's default
        comm_range=COMM_RANGE,
        cav_counts=range(1, 9),  # supported CAV counts (placement needs road room)
        arrival_fraction=0.8,  # destination = 0.8 * (mid speed * max steps) = 800 m ahead (our choice)
    ),
    "intersection": dict(
        lanes=4,  # a 4-way intersection: 4 approach roads, one lane each way
        n_cavs=4,
        n_hdvs=2,
        max_steps=15,
        speed_range=(0.0, 9.0),
        simulation_frequency=10,
        reward_weights=(1.0, -5.0, 1.0, 0.0),
        reward_speed_range=(7.0, 9.0),  # v2: highway-env IntersectionEnv's default
        comm_range=COMM_RANGE,
        cav_counts=range(1, 13),  # Table II needs 2, 4, 6, 8, 10; up to 3 per approach road
    ),
    "merge": dict(
        lanes=3,  # highway-env's merge road: 2 main lanes + the ramp (3 lanes in the merge zone)
        n_cavs=3,
        n_hdvs=2,
        max_steps=15,
        speed_range=(20.0, 30.0),
        simulation_frequency=15,
        reward_weights=(0.4, -1.0, 1.0, -0.5),
        reward_speed_range=(20.0, 30.0),  # v2: highway-env MergeEnv's default
        comm_range=COMM_RANGE,
        cav_counts=range(1, 5),  # 2 ramp slots + 2 main-road slots
    ),
}

# Choices the paper leaves open, written down once (also in docs/scenarios.md):
# A documented variant of Table IV's highway, reported as an extra column: on
# the 800 m highway a CAV that just holds the minimum speed (20 m/s x 40 s) arrives, so "always
# SLOWER" reaches 92% and the column cannot tell methods apart. At 1000 m (= mid speed x 40 s) a
# CAV must average 25 m/s: it has to overtake the slower human drivers instead of queueing behind
# them. Everything else is Table IV's highway.
SCENARIOS["highway-far"] = dict(SCENARIOS["highway"], arrival_fraction=1.0, variant_of="highway")
MERGE_ARRIVAL_X = 370.0  # [m] past the merge zone (ends at x = 310), highway-env's own end line
INTERSECTION_EXIT_DISTANCE = 25.0  # [m] along the exit lane, as highway-env's has_arrived
MIN_SPAWN_GAP = 15.0  # [m] minimum centre distance between spawned vehicles in one lane

# make_env's override keys, with what each means.
VERSIONS = {
    "v2": "highway-env's reward per scenario, arrival that pays, a solvable intersection (default)",
    "v1": "the first definition: raw weighted reward, arrived CAVs earn nothing, Table IV-only "
    "intersection geometry (kept so that runs trained with it can be re-evaluated)",
}

OVERRIDES = {
    "version": f"scenario definition, one of {sorted(VERSIONS)}",
    "n_cavs": "number of CAVs (agents)",
    "n_hdvs": "number of human-driven vehicles",
    "max_steps": "episode step limit",
    "comm_range": "V2V communication range [m]",
    "reward_weights": "[w_speed, w_col, w_arr, w_merge]",
    "lidar_frame": '"ego" (ray 0 along heading) or "world" (highway-env LidarObservation)',
    "render_mode": 'None or "rgb_array"',
    "seed": "seed of the first reset() called without a seed",
}
EGO_FEATURES = ["speed", "cos_heading", "sin_heading", "remaining_distance"]
SCENARIO_FEATURES = {
    "highway": ["lane"],
    "highway-far": ["lane"],
    "intersection": ["turn_left", "turn_straight", "turn_right"],  # exit offset 1, 2, 3 (see TURNS)
    "merge": ["on_ramp"],
}


def observation_layout(scenario: str) -> list[str]:
    """Names of the observation vector's entries, in order (see the module docstring)."""
    _check_scenario(scenario)
    lidar = [f"lidar_distance_{k}" for k in range(LIDAR_RAYS)]
    lidar += [f"lidar_relative_speed_{k}" for k in range(LIDAR_RAYS)]
    return lidar + EGO_FEATURES + SCENARIO_FEATURES[scenario]


def _check_scenario(scenario: str) -> None:
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid: {sorted(SCENARIOS)}")


# --------------------------------------------------------------------------------------------
# Vectorised LiDAR: all observers, all obstacles and all rays at once.
# --------------------------------------------------------------------------------------------
def _wrap_to_pi(x):
    """highway-env's utils.wrap_to_pi, elementwise."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


def _interval_distance(min_a, max_a, min_b, max_b):
    """highway-env's utils.interval_distance, elementwise (negative when intervals overlap)."""
    return np.where(min_a < min_b, min_b - max_a, min_a - max_b)


def _obstacle_corners(position: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners of each obstacle (highway-env's utils.rect_corners): (K,M,2), (K,M) x 3 -> (K,M,4,2)."""
    half_l, half_w = length / 2, width / 2
    local = np.stack(
        [
            np.stack([-half_l, -half_w], -1),
            np.stack([-half_l, +half_w], -1),
            np.stack([+half_l, +half_w], -1),
            np.stack([+half_l, -half_w], -1),
        ],
        axis=-2,
    )  # (K,M,4,2)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    return np.stack(
        [c * local[..., 0] + -s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1
    ) + position[..., None, :]  # (K,M,4,2)


def _covered_rays(corner_offset: np.ndarray, center_angle: np.ndarray, angle: float, cells: int,
                  highway_env_sector: bool) -> np.ndarray:
    """Rays that highway-env tests against each obstacle: the angular sector of its corners.

    corner_offset (K,M,4,2): corners relative to the observer; center_angle (K,M) -> covered (K,M,C) bool.
    highway_env_sector: lidar_scan's docstring."""
    corner_angle = np.arctan2(corner_offset[..., 1], corner_offset[..., 0]) + angle / 2
    k = np.arange(cells)[None, None, :]
    if highway_env_sector:
        min_angle, max_angle = corner_angle.min(-1), corner_angle.max(-1)
        wraps = (min_angle < -np.pi / 2) & (max_angle > np.pi / 2)  # sector across +-pi
        min_angle, max_angle = (
            np.where(wraps, max_angle, min_angle),
            np.where(wraps, min_angle + 2 * np.pi, max_angle),
        )
        start = np.floor(min_angle / angle).astype(int) % cells
        end = np.floor(max_angle / angle).astype(int) % cells
        covered = np.where(
            (start < end)[..., None],
            (k >= start[..., None]) & (k <= end[..., None]),
            (k >= start[..., None]) | (k <= end[..., None]),  # wraps around ray 0 (or all rays)
        )  # (K,M,C)
    else:
        spread = _wrap_to_pi(corner_angle - center_angle[..., None])  # corners around the centre
        start = np.floor((center_angle + spread.min(-1)) / angle).astype(int) % cells
        end = np.floor((center_angle + spread.max(-1)) / angle).astype(int) % cells
        covered = (k - start[..., None]) % cells <= ((end - start) % cells)[..., None]
    return covered


def _ray_rectangle_distance(origin: np.ndarray, direction: np.ndarray, corners: np.ndarray,
                            maximum_range: float) -> np.ndarray:
    """Segment/rectangle intersection for every (observer, obstacle, ray) (highway-env's
    utils.distance_to_rect): origin (K,2), direction (C,2), corners (K,M,4,2) -> distance (K,M,C), inf on a miss."""
    o = origin[:, None, :]  # (K,1,2)
    q = o[:, None, :, :] + maximum_range * direction[None, None, :, :]  # (K,1,C,2) ray ends
    qr = q - o[:, None, :, :]
    a, b, d = corners[..., 0, :], corners[..., 1, :], corners[..., 3, :]  # (K,M,2)
    u, v = b - a, d - a
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    u_, v_ = u[:, :, None, :], v[:, :, None, :]
    rqu = qr[..., 0] * u_[..., 0] + qr[..., 1] * u_[..., 1]  # (K,M,C)
    rqv = qr[..., 0] * v_[..., 0] + qr[..., 1] * v_[..., 1]
    ar = (a - origin[:, None, :])[:, :, None, :]
    br = (b - origin[:, None, :])[:, :, None, :]
    dr = (d - origin[:, None, :])[:, :, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        i1a = (ar[..., 0] * u_[..., 0] + ar[..., 1] * u_[..., 1]) / rqu
        i1b = (br[..., 0] * u_[..., 0] + br[..., 1] * u_[..., 1]) / rqu
        i2a = (ar[..., 0] * v_[..., 0] + ar[..., 1] * v_[..., 1]) / rqv
        i2b = (dr[..., 0] * v_[..., 0] + dr[..., 1] * v_[..., 1]) / rqv
        lo1, hi1 = np.where(rqu >= 0, i1a, i1b), np.where(rqu >= 0, i1b, i1a)
        lo2, hi2 = np.where(rqv >= 0, i2a, i2b), np.where(rqv >= 0, i2b, i2a)
        hit = (
            (_interval_distance(lo1, hi1, lo2, hi2) <= 0)
            & (_interval_distance(0.0, 1.0, lo1, hi1) <= 0)
            & (_interval_distance(0.0, 1.0, lo2, hi2) <= 0)
        )
        entry = np.where(lo2 > lo1, lo2, lo1)  # Python's max(lo1, lo2)
        ray_distance = np.where(hit, entry * np.linalg.norm(qr, axis=-1), np.inf)
    return ray_distance


def lidar_scan(
    origin: np.ndarray,
    origin_velocity: np.ndarray,
    obstacle_position: np.ndarray,
    obstacle_velocity: np.ndarray,
    obstacle_heading: np.ndarray,
    obstacle_length: np.ndarray,
    obstacle_width: np.ndarray,
    obstacle_valid: np.ndarray,
    cells: int = LIDAR_RAYS,
    maximum_range: float = LIDAR_RANGE,
    highway_env_sector: bool = True,
) -> np.ndarray:
    """Ray-cast LiDAR for K observers against M rectangles, in one numpy pass.

    It computes exactly what highway-env's `LidarObservation.trace` computes one obstacle and
    one ray at a time (same arithmetic, same tie-breaking, same quirks), with ray k along angle
    k * 2*pi/cells of the frame the inputs are given in. To get the ego frame, pass positions
    and velocities rotated into the observer's frame (see `_ego_frame`).

    highway_env_sector=True reproduces a quirk of LidarObservation: for an obstacle whose
    corners straddle the -x direction (angle +-pi) it tests only the rays between its most
    positive corner angle and its most negative one + 2*pi, so some rays that do hit it are
    never tested. False tests the obstacle's whole angular sector (measured around its centre
    direction), which makes the scan exactly rotation-equivariant; the ego frame uses it.

    Shapes (K observers, M obstacles, C = cells):
        origin (K,2), origin_velocity (K,2)
        obstacle_position / obstacle_velocity (K,M,2); obstacle_heading / _length / _width (K,M)
        obstacle_valid (K,M) bool: False for the observer itself, non-solid or padded obstacles
        returns (K,C,2): [distance, relative speed along the ray], unnormalised
    """
    if obstacle_position.shape[1] == 0:  # nothing on the road but the observers
        return np.full((origin.shape[0], cells, 2), maximum_range)
    angle = 2 * np.pi / cells
    rays = np.arange(cells)
    direction = np.stack([np.cos(rays * angle), np.sin(rays * angle)], axis=-1)  # (C,2)
    o = origin[:, None, :]  # (K,1,2)

    # Centre of each obstacle: distance, angle, ray index (highway-env's position_to_angle).
    offset = obstacle_position - o  # (K,M,2)
    center_distance = np.linalg.norm(offset, axis=-1)
    valid = obstacle_valid & (center_distance <= maximum_range)
    center_angle = np.arctan2(offset[..., 1], offset[..., 0]) + angle / 2
    center_index = np.floor(center_angle / angle).astype(int) % cells  # (K,M)

    corners = _obstacle_corners(obstacle_position, obstacle_heading, obstacle_length, obstacle_width)  # (K,M,4,2)
    k = rays[None, None, :]
    covered = _covered_rays(corners - o[:, :, None, :], center_angle, angle, cells, highway_env_sector)  # (K,M,C)

    # Segment/rectangle intersection for every (observer, obstacle, ray) (utils.distance_to_rect).
    ray_distance = _ray_rectangle_distance(origin, direction, corners, maximum_range)  # (K,M,C)

    # Candidate distances per (observer, obstacle, ray): the ray hits in the covered sector, and
    # highway-env's extra "centre" reading (centre distance - width / 2) on the centre ray.
    candidate = np.where(covered & valid[..., None], ray_distance, np.inf)
    center_candidate = np.where(valid, center_distance - obstacle_width / 2, np.inf)
    on_center_ray = k == center_index[..., None]
    candidate = np.where(on_center_ray, np.minimum(candidate, center_candidate[..., None]), candidate)

    # highway-env keeps a reading when distance <= current (so the last of equal readings wins)
    # and starts each ray at maximum_range: take the minimum, ties to the last obstacle.
    candidate = np.where(candidate <= maximum_range, candidate, np.inf)
    n_obstacles = candidate.shape[1]
    best = n_obstacles - 1 - np.argmin(candidate[:, ::-1, :], axis=1)  # (K,C)
    best_distance = np.take_along_axis(candidate, best[:, None, :], axis=1)[:, 0, :]
    relative_velocity = obstacle_velocity - origin_velocity[:, None, :]  # (K,M,2)
    along_ray = relative_velocity @ direction.T  # (K,M,C)
    best_speed = np.take_along_axis(along_ray, best[:, None, :], axis=1)[:, 0, :]
    seen = np.isfinite(best_distance)
    return np.stack(
        [np.where(seen, best_distance, maximum_range), np.where(seen, best_speed, maximum_range)],
        axis=-1,
    )


def _rotation(theta: np.ndarray) -> np.ndarray:
    """(K,) angles -> (K,2,2) rotation matrices."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _ego_frame(origin, origin_velocity, heading, position, velocity, obstacle_heading):
    """Express the scene in each observer's frame (origin at the observer, x along its heading)."""
    to_ego = _rotation(-heading)  # (K,2,2)
    position = np.einsum("kij,kmj->kmi", to_ego, position - origin[:, None, :])
    velocity = np.einsum("kij,kmj->kmi", to_ego, velocity)
    origin_velocity = np.einsum("kij,kj->ki", to_ego, origin_velocity)
    return np.zeros_like(origin), origin_velocity, position, velocity, obstacle_heading - heading[:, None]


# --------------------------------------------------------------------------------------------
# Vectorised lane look-up. Every vehicle asks highway-env's RoadNetwork.get_closest_lane_index
# for its lane after every simulation frame; the stock method loops over all lanes in Python
# and is about half of an intersection step. This computes the same distances for all lanes at
# once (same formulas, same lane order, first minimum wins) and is checked against the stock
# method in tests/test_env.py.
# --------------------------------------------------------------------------------------------
class VectorisedClosestLane:
    """Drop-in replacement for `RoadNetwork.get_closest_lane_index` on one network.

    Supports networks made of StraightLane, SineLane and CircularLane (all three scenarios);
    `install` leaves any other network untouched.
    """

    def __init__(self, network) -> None:
        self.indexes, lanes = [], []
        for _from, to_dict in network.graph.items():
            for _to, lane_list in to_dict.items():
                for _id, lane in enumerate(lane_list):
                    self.indexes.append((_from, _to, _id))
                    lanes.append(lane)
        kind = np.array([isinstance(l, CircularLane) for l in lanes])
        self.is_circular = kind
        self.is_sine = np.array([isinstance(l, SineLane) for l in lanes])
        straightish = ~kind
        get = lambda attr, default: np.array(  # noqa: E731
            [getattr(l, attr) if ok else default for l, ok in zip(lanes, straightish)], dtype=float
        )
        getc = lambda attr, default: np.array(  # noqa: E731
            [getattr(l, attr) if ok else default for l, ok in zip(lanes, kind)], dtype=float
        )
        self.start = np.array([l.start if ok else (0.0, 0.0) for l, ok in zip(lanes, straightish)], dtype=float)
        self.direction_ = np.array([l.direction if ok else (1.0, 0.0) for l, ok in zip(lanes, straightish)], dtype=float)
        self.lateral = np.array(
            [l.direction_lateral if ok else (0.0, 1.0) for l, ok in zip(lanes, straightish)], dtype=float
        )
        self.heading = get("heading", 0.0)
        self.amplitude = np.array([l.amplitude if s else 0.0 for l, s in zip(lanes, self.is_sine)])
        self.pulsation = np.array([l.pulsation if s else 0.0 for l, s in zip(lanes, self.is_sine)])
        self.phase = np.array([l.phase if s else 0.0 for l, s in zip(lanes, self.is_sine)])
        self.center = np.array([l.center if ok else (0.0, 0.0) for l, ok in zip(lanes, kind)], dtype=float)
        self.radius = getc("radius", 1.0)
        self.start_phase = getc("start_phase", 0.0)
        self.turn = getc("direction", 1.0)  # CircularLane.direction: +1 clockwise, -1 otherwise
        self.length = np.array([l.length for l in lanes], dtype=float)

    @classmethod
    def install(cls, network) -> None:
        lanes = [l for to_dict in network.graph.values() for ls in to_dict.values() for l in ls]
        if all(type(l) in (StraightLane, SineLane, CircularLane) for l in lanes):
            network.get_closest_lane_index = cls(network)

    def __call__(self, position: np.ndarray, heading: float | None = None):
        position = np.asarray(position, dtype=float)
        # Straight and sine lanes (StraightLane.local_coordinates, SineLane.local_coordinates).
        delta = position - self.start
        s = delta[:, 0] * self.direction_[:, 0] + delta[:, 1] * self.direction_[:, 1]
        r = delta[:, 0] * self.lateral[:, 0] + delta[:, 1] * self.lateral[:, 1]
        sine_arg = self.pulsation * s + self.phase
        r = np.where(self.is_sine, r - self.amplitude * np.sin(sine_arg), r)
        lane_heading = np.where(
            self.is_sine, self.heading + np.arctan(self.amplitude * self.pulsation * np.cos(sine_arg)), self.heading
        )
        # Circular lanes (CircularLane.local_coordinates, heading_at).
        cdelta = position - self.center
        phi = np.arctan2(cdelta[:, 1], cdelta[:, 0])
        phi = self.start_phase + _wrap_to_pi(phi - self.start_phase)
        radius_now = np.sqrt(cdelta[:, 0] ** 2 + cdelta[:, 1] ** 2)
        cs = self.turn * (phi - self.start_phase) * self.radius
        cr = self.turn * (self.radius - radius_now)
        c_heading = self.turn * cs / self.radius + self.start_phase + np.pi / 2 * self.turn
        s = np.where(self.is_circular, cs, s)
        r = np.where(self.is_circular, cr, r)
        # AbstractLane.distance / distance_with_heading (heading_weight 1).
        distance = np.abs(r) + np.maximum(s - self.length, 0) + np.maximum(0 - s, 0)
        if heading is not None:
            lane_heading = np.where(self.is_circular, c_heading, lane_heading)
            distance = distance + np.abs(_wrap_to_pi(heading - lane_heading))
        return self.indexes[int(np.argmin(distance))]


# --------------------------------------------------------------------------------------------
# highway-env side: an observation type, per-scenario vehicle set-up, shared bookkeeping.
# --------------------------------------------------------------------------------------------
class MultiAgentLidarObservation(ObservationType):
    """Observations of all N controlled vehicles as one (N, O) array (inactive rows are 0)."""

    def __init__(self, env: "_MultiAgentDriving", frame: str = "ego") -> None:
        super().__init__(env)
        self.frame = frame
        self.n_features = len(observation_layout(env.scenario))

    def space(self) -> gymnasium.spaces.Space:
        return gymnasium.spaces.Box(-2.0, 2.0, shape=(self.n_features,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        env = self.env
        n = len(env.controlled_vehicles)
        obs = np.zeros((n, self.n_features), dtype=np.float32)
        active = np.flatnonzero(env.active)
        if len(active):
            lidar = self.lidar(active) / LIDAR_RANGE  # (K,C,2)
            obs[active, :LIDAR_RAYS] = lidar[..., 0]
            obs[active, LIDAR_RAYS : 2 * LIDAR_RAYS] = lidar[..., 1]
            obs[active, 2 * LIDAR_RAYS :] = env.ego_features(active)
        return np.clip(obs, -2.0, 2.0)

    def lidar(self, observers: np.ndarray) -> np.ndarray:
        """(K,) indices of controlled vehicles -> (K, 64, 2) unnormalised LiDAR readings."""
        env = self.env
        obstacles = [o for o in env.road.vehicles + env.road.objects if o.solid]
        cavs = [env.controlled_vehicles[i] for i in observers]
        k, m = len(cavs), len(obstacles)
        position = np.array([o.position for o in obstacles], dtype=float).reshape(m, 2)
        velocity = np.array([o.velocity for o in obstacles], dtype=float).reshape(m, 2)
        heading = np.array([o.heading for o in obstacles], dtype=float)
        length = np.array([o.LENGTH for o in obstacles], dtype=float)
        width = np.array([o.WIDTH for o in obstacles], dtype=float)
        valid = np.array([[o is not cav for o in obstacles] for cav in cavs], dtype=bool).reshape(k, m)
        origin = np.array([cav.position for cav in cavs], dtype=float)
        origin_velocity = np.array([cav.velocity for cav in cavs], dtype=float)
        tile = lambda x: np.broadcast_to(x, (k,) + x.shape)  # noqa: E731
        position, velocity, heading = tile(position), tile(velocity), tile(heading)
        if self.frame == "ego":
            cav_heading = np.array([cav.heading for cav in cavs], dtype=float)
            origin, origin_velocity, position, velocity, heading = _ego_frame(
                origin, origin_velocity, cav_heading, position, velocity, heading
            )
        return lidar_scan(
            origin, origin_velocity, position, velocity, heading, tile(length), tile(width), valid,
            highway_env_sector=self.frame == "world",
        )


class IntersectionHDV(IDMVehicle):
    """IDM/MOBIL vehicle with highway-env's intersection tuning, as its own class.

    highway-env's IntersectionEnv._make_vehicles writes these values onto the IDMVehicle
    class itself, which changes every HDV built afterwards in the process (the highway and
    merge scenarios too). A subclass keeps them local to the intersection.
    """

    DISTANCE_WANTED = 7  # low jam distance
    COMFORT_ACC_MAX = 6
    COMFORT_ACC_MIN = -3


class _MultiAgentDriving:
    """Mixin put in front of a highway-env env class: what all three scenarios share.

    Subclasses define `scenario`, `_create_road` (usually highway-env's own) and
    `_place_vehicles` (CAVs, HDVs and destinations), and `_arrived(i)` / `_remaining(i)`.
    """

    scenario: str

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        table = SCENARIOS[cls.scenario]
        config.update(
            n_cavs=table["n_cavs"],
            n_hdvs=table["n_hdvs"],
            max_steps=table["max_steps"],
            comm_range=table["comm_range"],
            reward_weights=tuple(table["reward_weights"]),
            reward_speed_range=tuple(table["reward_speed_range"]),
            speed_range=tuple(table["speed_range"]),
            simulation_frequency=table["simulation_frequency"],
            policy_frequency=1,  # one decision per simulated second
            lidar_frame="ego",
            version="v2",
            spawn_probability=0.0,  # intersection: no HDVs spawned after reset (exact count)
        )
        config["duration"] = config["max_steps"]
        return config

    # ---- spaces -------------------------------------------------------------------------
    def define_spaces(self) -> None:
        lo, hi = self.config["speed_range"]
        self.observation_type = MultiAgentLidarObservation(self, frame=self.config["lidar_frame"])
        self.action_type = MultiAgentAction(
            self,
            action_config={
                "type": "DiscreteMetaAction",
                "longitudinal": True,
                "lateral": True,
                "target_speeds": np.linspace(lo, hi, 3),
            },
        )
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # ---- reset --------------------------------------------------------------------------
    def _reset(self) -> None:
        self._create_road()
        VectorisedClosestLane.install(self.road.network)
        self.controlled_vehicles = []
        self._place_vehicles()
        n = len(self.controlled_vehicles)
        self.active = np.ones(n, dtype=bool)  # False once arrived
        self.arrived = np.zeros(n, dtype=bool)
        self.arrived_now = np.zeros(n, dtype=bool)
        self.crashed_now = np.zeros(n, dtype=bool)
        self.agent_rewards = np.zeros(n)
        self.start_remaining = np.array([max(self._remaining(i), 1e-6) for i in range(n)])
        self.step_count = 0

    def _cav(self, lane_index, longitudinal: float, speed: float):
        """A CAV (highway-env's MDPVehicle through the action type) placed on a lane."""
        lane = self.road.network.get_lane(lane_index)
        vehicle = self.action_type.vehicle_class(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed
        )
        self.road.vehicles.append(vehicle)
        self.controlled_vehicles.append(vehicle)
        return vehicle

    def _hdv(self, lane_index, longitudinal: float, speed: float, vehicle_class=IDMVehicle):
        """An IDM/MOBIL human-driven vehicle with randomised behaviour parameters."""
        vehicle = vehicle_class.make_on_lane(self.road, lane_index, longitudinal, speed)
        vehicle.randomize_behavior()
        self.road.vehicles.append(vehicle)
        return vehicle

    def _free_slot(self, lanes: list, low: float, high: float, tries: int = 200):
        """Random (lane, longitudinal) at least MIN_SPAWN_GAP from every vehicle, from the seed."""
        for _ in range(tries):
            lane_index = lanes[self.np_random.integers(len(lanes))]
            x = self.np_random.uniform(low, high)
            point = self.road.network.get_lane(lane_index).position(x, 0.0)
            gaps = [  # MIN_SPAWN_GAP behind/ahead in the same lane, no overlap elsewhere
                np.linalg.norm(v.position - point) - (MIN_SPAWN_GAP if v.lane_index == lane_index else 6.0)
                for v in self.road.vehicles
            ]
            if all(g >= 0 for g in gaps):
                return lane_index, x
        raise RuntimeError(f"{self.scenario}: no free spawn slot in [{low}, {high}] m")

    # ---- one step -------------------------------------------------------------------------
    def _simulate(self, action=None) -> None:
        super()._simulate(action)
        self.step_count += 1
        n = len(self.controlled_vehicles)
        crashed = np.array([v.crashed for v in self.controlled_vehicles])
        self.crashed_now = crashed & self.active
        self.arrived_now = np.array([self.active[i] and self._arrived(i) for i in range(n)])
        self.arrived_now &= ~self.crashed_now
        # Arrived CAVs leave the road: no longer simulated, seen by LiDAR or able to collide.
        for i in np.flatnonzero(self.arrived_now):
            self.road.vehicles.remove(self.controlled_vehicles[i])
        self.arrived |= self.arrived_now

    def _reward(self, action) -> float:
        """Per-CAV rewards of this step into self.agent_rewards (N,); returns the team reward."""
        if self.config["version"] == "v1":
            self.agent_rewards = self._raw_weighted_rewards()
        else:
            # v2: highway-env's own reward of the matching env for every CAV still driving; an
            # arrived CAV earns `arrived_reward()` on this step and every later one (IntersectionEnv
            # replaces the reward by arrived_reward while has_arrived holds).
            driving = np.array([self._step_reward(v) for v in self.controlled_vehicles])
            self.agent_rewards = np.where(self.arrived, self.arrived_reward(), driving)
        return float(self.agent_rewards.mean())  # team reward: mean over all N CAVs

    def arrived_reward(self) -> float:
        """v2: what an arrived CAV earns per step until the episode ends: highway-env's
        arrived_reward = w_arr, raised to the best reward a driving CAV can get (w_speed at full
        speed) where w_arr is smaller (the highway's w_arr = 0), so arriving never costs reward;
        mapped to [0, 1] where the scenario's highway-env env normalises."""
        w_speed, _, w_arr, _ = self.config["reward_weights"]
        return float(self._normalise(max(w_arr, w_speed)))

    def _normalise(self, raw: float) -> float:
        """The scenario's highway-env normalisation of a raw weighted sum (identity if none)."""
        return raw

    def _step_reward(self, vehicle) -> float:
        """v2 reward of one driving CAV: its scenario's highway-env reward function."""
        raise NotImplementedError

    def _raw_weighted_rewards(self) -> np.ndarray:
        """v1: w_speed * r_speed + w_col * crashed + w_arr * arrived_now + w_merge * r_merge with
        r_speed over the scenario's speed range; 0 for arrived CAVs after their arrival step."""
        w_speed, w_col, w_arr, w_merge = self.config["reward_weights"]
        lo, hi = self.config["speed_range"]
        speed = np.array([v.speed for v in self.controlled_vehicles])
        r_speed = np.clip((speed - lo) / (hi - lo), 0.0, 1.0)
        r_merge = self._merge_cost() if w_merge else 0.0
        acting = self.active  # CAVs that acted this step (arrivals are still counted)
        rewards = w_speed * r_speed + w_col * self.crashed_now + w_arr * self.arrived_now
        return np.where(acting, rewards + w_merge * r_merge, 0.0)

    def _merge_cost(self) -> float:
        """highway-env MergeEnv's `merging_speed_reward`: slow vehicles on the merge lane."""
        return sum(
            (v.target_speed - v.speed) / v.target_speed
            for v in self.road.vehicles
            if v.lane_index == ("b", "c", 2) and isinstance(v, ControlledVehicle)
        )

    def _rewards(self, action) -> dict:
        return {}

    def _is_terminated(self) -> bool:
        return bool(self.crashed_now.any() or (self.arrived | ~self.active).all())

    def _is_truncated(self) -> bool:
        return self.step_count >= self.config["max_steps"]

    def _info(self, obs, action=None) -> dict:
        return {}

    def ego_features(self, indices: np.ndarray) -> np.ndarray:
        """(K,) CAV indices -> (K, 4 + scenario features), see observation_layout()."""
        lo, hi = self.config["speed_range"]
        rows = []
        for i in indices:
            v = self.controlled_vehicles[i]
            remaining = self._remaining(i) / self.start_remaining[i]
            rows.append(
                [v.speed / hi, np.cos(v.heading), np.sin(v.heading), remaining]
                + self._scenario_features(i)
            )
        return np.array(rows, dtype=np.float32)

    def comm_mask(self, comm_range: float) -> np.ndarray:
        """(N,N) bool: both CAVs active and within comm_range of each other; diagonal False."""
        position = np.array([v.position for v in self.controlled_vehicles])
        distance = np.linalg.norm(position[:, None, :] - position[None, :, :], axis=-1)
        mask = (distance <= comm_range) & self.active[:, None] & self.active[None, :]
        np.fill_diagonal(mask, False)
        return mask


class HighwayScenario(_MultiAgentDriving, HighwayEnv):
    """Highway: 4 lanes, CAVs and HDVs at random lanes, positions and speeds (Table IV)."""

    scenario = "highway"

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(lanes_count=SCENARIOS[cls.scenario]["lanes"])
        return config

    def _place_vehicles(self) -> None:
        lo, hi = self.config["speed_range"]
        lanes = [("0", "1", i) for i in range(self.config["lanes_count"])]
        n_vehicles = self.config["n_cavs"] + self.config["n_hdvs"]
        # All vehicles share a stretch of road long enough for ~2 per lane per 30 m.
        span = max(60.0, 30.0 * n_vehicles / len(lanes) * 2)
        kinds = ["cav"] * self.config["n_cavs"] + ["hdv"] * self.config["n_hdvs"]
        kinds = [kinds[j] for j in self.np_random.permutation(len(kinds))]
        self.destination_x = []
        arrive = SCENARIOS[self.scenario]["arrival_fraction"] * (lo + hi) / 2 * self.config["max_steps"]
        for kind in kinds:
            lane, x = self._free_slot(lanes, 50.0, 50.0 + span)
            speed = self.np_random.uniform(lo, hi)
            if kind == "cav":
                vehicle = self._cav(lane, x, speed)
                self.destination_x.append(vehicle.position[0] + arrive)
            else:
                self._hdv(lane, x, speed).target_speed = self.np_random.uniform(lo, hi)

    def _step_reward(self, vehicle) -> float:
        """highway-env HighwayEnv._reward with Table IV's weights (right_lane_reward off, as Table
        IV gives it no weight): w_speed * clip(lmap(forward speed v cos(heading), [20, 30], [0, 1]))
        + w_col * crashed, normalised (normalize_reward, on by default), times on_road."""
        w_speed, w_col, _, _ = self.config["reward_weights"]
        forward_speed = vehicle.speed * np.cos(vehicle.heading)
        scaled = np.clip(utils.lmap(forward_speed, self.config["reward_speed_range"], [0, 1]), 0, 1)
        raw = w_speed * scaled + w_col * float(vehicle.crashed)
        return self._normalise(raw) * float(vehicle.on_road)

    def _normalise(self, raw: float) -> float:
        """HighwayEnv: lmap from [collision_reward, high_speed_reward + right_lane_reward] to [0, 1]."""
        w_speed, w_col, _, _ = self.config["reward_weights"]
        return utils.lmap(raw, [w_col, w_speed], [0, 1])

    def _remaining(self, i: int) -> float:
        return max(self.destination_x[i] - self.controlled_vehicles[i].position[0], 0.0)

    def _arrived(self, i: int) -> bool:
        return self._remaining(i) <= 0.0

    def _scenario_features(self, i: int) -> list:
        lane = self.controlled_vehicles[i].lane_index[2]
        return [lane / max(self.config["lanes_count"] - 1, 1)]


class HighwayFarScenario(HighwayScenario):
    """The highway variant: destination 1000 m ahead instead of 800 m (see SCENARIOS)."""

    scenario = "highway-far"


class IntersectionScenario(_MultiAgentDriving, IntersectionEnv):
    """4-way intersection: CAVs on the four approach roads with random exits (Table IV).

    Table IV fixes 15 steps of 1 s and speeds in [0, 9] m/s but not where the CAVs start or
    where they count as arrived; `config["version"]` picks the geometry:

    - "v1": every CAV 60 m along its 100 m approach lane (+-2 m), 15 m further back per extra
      wave of four, arrived 25 m along the exit lane (highway-env's `has_arrived`). The four
      CAVs are ~40 m before the box at nearly the same moment: a privileged reservation
      planner reached 37-51% arrival in 15 steps, below the paper's learned rows.
    - "v2" (default): the CAVs come to the box one after another. Their order is a random
      permutation; the first starts V2_START m along its 100 m approach lane (which ends at the
      box), each next one V2_SPACING m further back, and CAVs on the
      same approach road at least V2_SAME_ROAD_GAP m apart. A CAV has arrived once it is
      V2_EXIT_DISTANCE m along its planned exit lane (its rear has then left the box).
      V2_SPACING sets how hard the task is: 0 m = all at once (always-FASTER crashes almost
      always), 12 m = 1.3 s apart at 9 m/s (always-FASTER gets through most of the time).
      At 5 m, 4 CAVs, 100 test seeds: the reservation planner (rules.IntersectionRule) 99%
      arrival / 0% collision, always-FASTER 22%, always-IDLE 31%, uniform random 22%.
    """

    scenario = "intersection"
    # exit = (entry + offset) % 4; roads 0 south, 1 west, 2 north, 3 east (highway-env), so coming
    # from the south, exit 1 (west) is a left turn.
    TURNS = {1: "left", 2: "straight", 3: "right"}

    # v2 geometry. The approach lane o{k} -> ir{k} is 100 m long and ends at the box.
    V2_START = 95.0  # [m] along the approach lane: the first CAV is 5 m before the box
    V2_SPACING = 5.0  # [m] between consecutive CAVs in the random order (0.56 s at 9 m/s)
    V2_SAME_ROAD_GAP = 12.0  # [m] at least, between centres of CAVs on one approach road
    V2_EXIT_DISTANCE = 5.0  # [m] along the planned exit lane: arrived (clear of the box)

    def _create_road(self) -> None:
        self._make_road()

    @property
    def exit_distance(self) -> float:
        """[m] along the planned exit lane at which a CAV has arrived (depends on the version)."""
        return INTERSECTION_EXIT_DISTANCE if self.config["version"] == "v1" else self.V2_EXIT_DISTANCE

    def _v2_starts(self, n: int) -> np.ndarray:
        """v2: (n,) start positions along the approach lanes, CAV k on road k % 4.

        A random permutation gives each CAV its rank in the order of arrival at the box; rank r
        starts V2_START - r * V2_SPACING m along its lane. Going from the front to the back, a
        CAV that would be closer than V2_SAME_ROAD_GAP to the CAV ahead on its own road is
        pushed back to exactly that gap (only for n > 4, as with n <= 4 each road has one CAV).
        """
        rank = self.np_random.permutation(n)
        start = self.V2_START - self.V2_SPACING * rank.astype(float)
        last_on_road: dict[int, float] = {}
        for k in np.argsort(rank):  # front to back
            road = k % 4
            if road in last_on_road:
                start[k] = min(start[k], last_on_road[road] - self.V2_SAME_ROAD_GAP)
            last_on_road[road] = start[k]
        return start

    def _place_vehicles(self) -> None:
        lo, hi = self.config["speed_range"]
        self.entry, self.exit = [], []
        v1 = self.config["version"] == "v1"
        starts = None if v1 else self._v2_starts(self.config["n_cavs"])
        for k in range(self.config["n_cavs"]):
            entry = k % 4  # one CAV per approach road, then the next slot further back
            offset = self.np_random.integers(1, 4)  # right, straight or left: never the entry
            if v1:  # 60 m along the approach, 15 m further back per wave, +-2 m
                longitudinal = 60.0 - 15.0 * (k // 4) + self.np_random.uniform(-2.0, 2.0)
            else:
                longitudinal = float(starts[k])
            speed = self.np_random.uniform((lo + hi) / 2, hi)
            vehicle = self._cav((f"o{entry}", f"ir{entry}", 0), longitudinal, speed)
            vehicle.plan_route_to(f"o{(entry + offset) % 4}")
            self.entry.append(entry)
            self.exit.append((entry + offset) % 4)
        entries = [(f"o{entry}", f"ir{entry}", 0) for entry in range(4)]
        for _ in range(self.config["n_hdvs"]):
            lane, x = self._free_slot(entries, 0.0, 95.0)  # random approach road and position
            entry = int(lane[0][1])
            exit_ = (entry + self.np_random.integers(1, 4)) % 4  # random exit, never the entry
            hdv = self._hdv(lane, x, self.np_random.uniform((lo + hi) / 2, hi), IntersectionHDV)
            hdv.plan_route_to(f"o{exit_}")

    def _exit_progress(self, i: int) -> float | None:
        """Distance travelled along the CAV's *planned* exit lane, or None if not on it."""
        v = self.controlled_vehicles[i]
        if v.lane_index[:2] != (f"il{self.exit[i]}", f"o{self.exit[i]}"):
            return None
        return v.lane.local_coordinates(v.position)[0]

    def _arrived(self, i: int) -> bool:
        progress = self._exit_progress(i)
        return progress is not None and progress >= self.exit_distance

    def _remaining(self, i: int) -> float:
        """Straight-line distance to the arrival point on the planned exit lane."""
        lane = self.road.network.get_lane((f"il{self.exit[i]}", f"o{self.exit[i]}", 0))
        target = lane.position(self.exit_distance, 0.0)
        distance = float(np.linalg.norm(self.controlled_vehicles[i].position - target))
        progress = self._exit_progress(i)
        return 0.0 if progress is not None and progress >= self.exit_distance else distance

    def _scenario_features(self, i: int) -> list:
        turn = (self.exit[i] - self.entry[i]) % 4
        return [float(turn == 1), float(turn == 2), float(turn == 3)]

    def _step_reward(self, vehicle) -> float:
        """highway-env IntersectionEnv._agent_reward (normalize_reward off, its default):
        w_col * crashed + w_speed * clip(lmap(speed, [7, 9], [0, 1])), times on_road; speed pays
        only above 7 m/s. (Arrival replaces it by arrived_reward = w_arr: `arrived_reward`.)"""
        w_speed, w_col, _, _ = self.config["reward_weights"]
        scaled = np.clip(utils.lmap(vehicle.speed, self.config["reward_speed_range"], [0, 1]), 0, 1)
        return (w_col * float(vehicle.crashed) + w_speed * scaled) * float(vehicle.on_road)


class MergeScenario(_MultiAgentDriving, MergeEnv):
    """Lane merging: CAVs on the ramp and the main road, HDVs on the main road (Table IV)."""

    scenario = "merge"

    def _create_road(self) -> None:
        self._make_road()

    def _place_vehicles(self) -> None:
        lo, hi = self.config["speed_range"]
        # CAV slots in order: ramp, main lane 1, main lane 0, ramp (further back).
        slots = [(("j", "k", 0), 90.0, 120.0), (("a", "b", 1), 40.0, 110.0),
                 (("a", "b", 0), 40.0, 110.0), (("j", "k", 0), 40.0, 75.0)]
        for k in range(self.config["n_cavs"]):
            lane, low, high = slots[k]
            lane, x = self._free_slot([lane], low, high)
            self._cav(lane, x, self.np_random.uniform(lo, (lo + hi) / 2))
        for _ in range(self.config["n_hdvs"]):
            lane, x = self._free_slot([("a", "b", 0), ("a", "b", 1)], 0.0, 130.0)
            hdv = self._hdv(lane, x, self.np_random.uniform(lo, hi))
            hdv.target_speed = self.np_random.uniform(lo, hi)

    def _arrived(self, i: int) -> bool:
        v = self.controlled_vehicles[i]
        return v.lane_index[:2] == ("c", "d") and v.position[0] >= MERGE_ARRIVAL_X

    def _remaining(self, i: int) -> float:
        return max(MERGE_ARRIVAL_X - self.controlled_vehicles[i].position[0], 0.0)

    def _step_reward(self, vehicle) -> float:
        """highway-env MergeEnv._reward with Table IV's weights (right_lane and lane_change terms
        off: no Table IV weight): w_speed * lmap(speed, [20, 30], [0, 1]) (unclipped, as MergeEnv)
        + w_col * crashed + w_merge * merging cost (slow vehicles on the merge lane), normalised."""
        w_speed, w_col, _, w_merge = self.config["reward_weights"]
        scaled = utils.lmap(vehicle.speed, self.config["reward_speed_range"], [0, 1])
        raw = w_speed * scaled + w_col * float(vehicle.crashed) + w_merge * self._merge_cost()
        return self._normalise(raw)

    def _normalise(self, raw: float) -> float:
        """MergeEnv: lmap from [collision + merging_speed, high_speed + right_lane] to [0, 1]; the
        upper end is raised to w_arr (the arrival term MergeEnv lacks), as IntersectionEnv
        normalises over [collision, arrived], so an arrived CAV earns exactly 1."""
        w_speed, w_col, w_arr, w_merge = self.config["reward_weights"]
        return utils.lmap(raw, [w_col + w_merge, max(w_speed, w_arr)], [0, 1])

    def _scenario_features(self, i: int) -> list:
        lane_index = self.controlled_vehicles[i].lane_index
        return [float(lane_index[:2] in (("j", "k"), ("k", "b")) or lane_index == ("b", "c", 2))]


CORE_ENVS = {"highway": HighwayScenario, "highway-far": HighwayFarScenario, "intersection": IntersectionScenario, "merge": MergeScenario}


# --------------------------------------------------------------------------------------------
# PettingZoo side.
# --------------------------------------------------------------------------------------------
@dataclass
class _EpisodeTally:
    team_return: float = 0.0
    steps: int = 0


class CAVParallelEnv(ParallelEnv):
    """PettingZoo ParallelEnv over one scenario; agents `cav_0 ... cav_{N-1}`.

    Extra attributes: `comm_mask` (N,N) bool for the current state, `active_mask` (N,) bool,
    `episode_metrics` (dict, once the episode has ended), `core` (the highway-env env).
    """

    metadata = {"name": "intnet_cav_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, scenario: str, render_mode: str | None = None, seed: int | None = None, **config):
        self.scenario = scenario
        self.render_mode = render_mode
        self._next_seed = seed
        self.core = CORE_ENVS[scenario](config=config, render_mode=render_mode)
        n = self.core.config["n_cavs"]
        self.possible_agents = [f"cav_{i}" for i in range(n)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}  # agent name -> CAV index
        self.agents = []
        self.comm_range = float(self.core.config["comm_range"])
        self._observation_space = self.core.observation_type.space()
        self._action_space = gymnasium.spaces.Discrete(5)
        self.episode_metrics = None

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return copy.deepcopy(self._observation_space)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return gymnasium.spaces.Discrete(5)

    @property
    def active_mask(self) -> np.ndarray:
        return self.core.active.copy()

    def _observations(self, obs: np.ndarray) -> dict:
        return {a: obs[self._index[a]] for a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is None and self._next_seed is not None:
            seed, self._next_seed = self._next_seed, None
        obs, _ = self.core.reset(seed=seed)
        self.agents = list(self.possible_agents)
        self.comm_mask = self.core.comm_mask(self.comm_range)
        self._returns = np.zeros(len(self.possible_agents))
        self._tally = _EpisodeTally()
        self.episode_metrics = None
        return self._observations(obs), {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise ValueError("step() called on a finished episode; call reset() first")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(
                f"actions for agents that are not active: {sorted(unknown)}; active: {self.agents}"
            )
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"missing actions for active agents {sorted(missing)}")
        joint = []
        for i, agent in enumerate(self.possible_agents):
            action = actions.get(agent, 1)  # inactive CAVs are off the road; IDLE is a no-op
            if not (isinstance(action, (int, np.integer)) and 0 <= int(action) < 5):
                raise ValueError(
                    f"action {action!r} for {agent} is out of range; valid: integers 0..4 "
                    "(0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER)"
                )
            joint.append(int(action))
        acting = list(self.agents)
        obs, team_reward, terminated, truncated, _ = self.core.step(tuple(joint))
        core = self.core
        self._returns += core.agent_rewards
        self._tally.team_return += team_reward
        self._tally.steps += 1
        index = self._index
        observations = {a: obs[index[a]] for a in acting}
        rewards = {a: float(core.agent_rewards[index[a]]) for a in acting}
        terminations = {a: bool(terminated or core.arrived_now[index[a]]) for a in acting}
        truncations = {a: bool(truncated and not terminations[a]) for a in acting}
        # The steps an all-arrived episode skips (v2): every CAV would earn arrived_reward on each.
        all_arrived = bool(core.arrived.all())
        tail_steps = core.config["max_steps"] - core.step_count if all_arrived and core.config["version"] != "v1" else 0
        infos = {
            a: {"team_reward": float(team_reward), "arrived": bool(core.arrived[index[a]]),
                "crashed": bool(core.controlled_vehicles[index[a]].crashed),
                "cav_rewards": core.agent_rewards.astype(np.float32), "tail_steps": int(tail_steps),
                "tail_reward": core.arrived_reward() if tail_steps else 0.0}
            for a in acting
        }
        core.active &= ~core.arrived_now
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        self.comm_mask = core.comm_mask(self.comm_range)
        if not self.agents:
            tail = tail_steps * core.arrived_reward() if tail_steps else 0.0
            self.episode_metrics = {
                "arrived_all": all_arrived,
                "collided": bool(any(v.crashed for v in core.controlled_vehicles)),
                "team_return": float(self._tally.team_return + tail),
                "agent_returns": [float(r + tail) for r in self._returns],
                "steps": self._tally.steps,
                "tail_steps": int(tail_steps),
            }
            for a in acting:
                infos[a]["episode"] = dict(self.episode_metrics)
        return observations, rewards, terminations, truncations, infos

    def render(self):
        if self.render_mode is None:
            raise ValueError('render() needs make_env(..., render_mode="rgb_array")')
        return self.core.render()

    def cav_positions(self) -> np.ndarray:
        """(N,2) world positions of the CAVs (arrived ones keep their last position)."""
        return np.array([v.position for v in self.core.controlled_vehicles])

    def pixel_positions(self) -> np.ndarray:
        """(N,2) pixel coordinates of the CAVs in the last rendered frame (for drawing links)."""
        viewer = self.core.viewer
        if viewer is None:
            raise ValueError("pixel_positions() needs a frame: call render() first")
        return np.array([viewer.sim_surface.pos2pix(*p) for p in self.cav_positions()])

    def close(self):
        self.core.close()


def make_env(scenario: str, **overrides) -> CAVParallelEnv:
    """Build one of the paper's scenarios as a PettingZoo ParallelEnv (see module docstring).

    `overrides` may contain the keys of OVERRIDES; anything else raises a ValueError, because
    highway-env itself silently accepts unknown configuration keys.
    """
    _check_scenario(scenario)
    unknown = set(overrides) - set(OVERRIDES)
    if unknown:
        raise ValueError(f"unknown override(s) {sorted(unknown)}; valid: {sorted(OVERRIDES)}")
    table = SCENARIOS[scenario]
    config = {k: v for k, v in overrides.items() if v is not None and k not in ("render_mode", "seed")}
    n_cavs = config.get("n_cavs", table["n_cavs"])
    if not isinstance(n_cavs, (int, np.integer)) or n_cavs not in table["cav_counts"]:
        counts = table["cav_counts"]
        raise ValueError(
            f"{scenario} supports n_cavs in {counts.start}..{counts.stop - 1}, got {n_cavs!r}"
        )
    if "n_hdvs" in config and not (isinstance(config["n_hdvs"], (int, np.integer)) and 0 <= config["n_hdvs"] <= 8):
        raise ValueError(f"n_hdvs must be an integer in 0..8, got {config['n_hdvs']!r}")
    if "max_steps" in config:
        if not (isinstance(config["max_steps"], (int, np.integer)) and config["max_steps"] >= 1):
            raise ValueError(f"max_steps must be a positive integer, got {config['max_steps']!r}")
        config["duration"] = config["max_steps"]
    if "comm_range" in config and not config["comm_range"] >= 0:
        raise ValueError(f"comm_range must be >= 0 metres, got {config['comm_range']!r}")
    if "reward_weights" in config and len(config["reward_weights"]) != 4:
        raise ValueError("reward_weights must have 4 entries [w_speed, w_col, w_arr, w_merge]")
    if config.get("version", "v2") not in VERSIONS:
        raise ValueError(f"version must be one of {sorted(VERSIONS)}, got {config['version']!r}")
    if config.get("lidar_frame", "ego") not in ("ego", "world"):
        raise ValueError(f"lidar_frame must be 'ego' or 'world', got {config['lidar_frame']!r}")
    render_mode = overrides.get("render_mode")
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    return CAVParallelEnv(scenario, render_mode=render_mode, seed=overrides.get("seed"), **config)
