"""A batched, compiled twin of env.py: B copies of one scenario stepped at once (docs/engine.md).

env.py (highway-env 1.12.1) is the reference simulator; this file re-implements exactly what one
of its steps does, for arrays of shape (B, vehicles, ...) in float64, with numba-compiled loops
that follow highway-env's code line by line. Every function below names the highway-env
function it mirrors. Nothing here is new behaviour: where highway-env has a quirk (an order-
dependent update, a rotation by +angle where -angle was meant), the quirk is copied, because the
point is that a policy trained here meets the same world in env.py. tests/test_engine.py and
`python -m tools.bench parity` step both simulators side by side with the same actions and compare
every observation, reward, crash, arrival, communication mask and episode end.

Usage::

    engine = BatchedScenario("highway", n_envs=256, seed=0)
    obs = engine.reset()                               # (B, N, O) float32
    out = engine.step(actions)                         # actions: (B, N) ints 0..4
    out.obs, out.rewards, out.acting, out.done, out.episodes   # see StepResult

What is simulated (all of it mirrors highway-env; the "mirrors" line of each function says where):
- the road network of the scenario (StraightLane, SineLane, CircularLane), built by env.py and
  copied into flat tables, so the geometry is highway-env's own;
- CAVs = MDPVehicle (meta-actions, target speeds, lane targets, cascaded steering control),
  HDVs = IDMVehicle with MOBIL lane changes (the intersection's IDM tuning and RegulatedRoad's
  priority/yielding rules), obstacles (the merge lane's end);
- the kinematic bicycle model, pending impacts, lane re-assignment, the separating-axis
  collision test, all per frame at the scenario's simulation frequency;
- env.py's LiDAR (ego or world frame), observation layout, rewards (v2 and v1), arrival,
  removal of arrived CAVs, the intersection's clearing of leaving HDVs, comm_mask, episode
  end and episode metrics. Finished envs reset automatically (`StepResult.episodes` holds the
  final metrics of every episode that ended in that step).

The reset mirrors env.py's `_place_vehicles` draw by draw with the same numpy Generator
(gymnasium's seeding), so `reset` with a seed gives exactly the state env.py's reset gives with
that seed (tested); `load_state` copies any highway-env state into the engine (for parity).

State layout: S[b, slot, column] float64 and I[b, slot, column] int64, one slot per vehicle in
highway-env's `road.vehicles` order (the order matters: highway-env updates vehicles one after
another), then the road's objects. Column names are the constants below.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import gymnasium
from gymnasium.utils import seeding
from numba import njit

import env as reference
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

# --------------------------------------------------------------------------------------------
# Constants, read from highway-env's classes (never retyped), and the state's column names.
# --------------------------------------------------------------------------------------------
TAU_PURSUIT = ControlledVehicle.TAU_PURSUIT
KP_A = ControlledVehicle.KP_A
KP_HEADING = ControlledVehicle.KP_HEADING
KP_LATERAL = ControlledVehicle.KP_LATERAL
MAX_STEERING_ANGLE = ControlledVehicle.MAX_STEERING_ANGLE
MAX_SPEED, MIN_SPEED = Vehicle.MAX_SPEED, Vehicle.MIN_SPEED
VEHICLE_DIAGONAL = np.sqrt(Vehicle.LENGTH ** 2 + Vehicle.WIDTH ** 2)  # RoadObject.diagonal
VEHICLE_LENGTH = AbstractLane.VEHICLE_LENGTH  # lane ends/starts are padded by this [m]
LIDAR_RAYS, LIDAR_RANGE = reference.LIDAR_RAYS, reference.LIDAR_RANGE
ACTIONS = {0: "LANE_LEFT", 1: "IDLE", 2: "LANE_RIGHT", 3: "FASTER", 4: "SLOWER"}
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)

# The observation: env.py's (the paper's, "paper") or one of two documented deviations that ask whether
# the policy can tell when it must brake (docs/coordination.md). They exist on the engine only: env.py,
# the reference, keeps the paper's observation, and the deviations are checked against the engine's own
# paper observation and state (tests/test_engine.py).
OBSERVATIONS = {
    "paper": "env.py's observation: LiDAR distances and relative speeds / 80, ego and scenario features",
    "target-speed": "+ a last entry: the target speed that FASTER/SLOWER set and IDLE keeps, / max speed "
                    "(the paper's vector holds the speed only)",
    "speed-scaled": "LiDAR relative speeds / max speed instead of / 80 (at the intersection / 80 leaves them "
                    "within about +-0.22), 0 on rays that hit nothing",
    "target-speed+speed-scaled": "both",
}


def observation_layout(scenario: str, observation_variant: str = "paper") -> list[str]:
    """Names of the engine's observation entries: env.observation_layout (+ "target_speed")."""
    if observation_variant not in OBSERVATIONS:
        raise ValueError(f"unknown observation_variant {observation_variant!r}; valid: {sorted(OBSERVATIONS)}")
    extra = ["target_speed"] if "target-speed" in observation_variant else []
    return reference.observation_layout(scenario) + extra

# float state S[b, slot, :]
X, Y, HEADING, SPEED, TARGET_SPEED, STEERING, ACCELERATION, IMPACT_X, IMPACT_Y = range(9)
DELTA, TIMER, LENGTH, WIDTH, DIAGONAL = range(9, 14)
N_FLOAT = 14
# int state I[b, slot, :]; a route is ROUTE_LEN (road, lane id) pairs, lane id -1 = None,
# ROUTE_LEN -1 = no route (route None), 0 = an emptied route ([]).
PRESENT, KIND, LANE, TARGET_LANE, SPEED_INDEX, CRASHED, HAS_IMPACT = range(7)
YIELDING, YIELD_TIMER, ROUTE_LEN, ROUTE = range(7, 11)
MAX_ROUTE = 8  # the intersection's longest planned route has 6 roads (around and back)
N_INT = ROUTE + 2 * MAX_ROUTE
CAV, HDV, OBSTACLE = 0, 1, 2  # KIND values

# lane table LP[lane, :] (float) and LI[lane, :] (int)
L_SX, L_SY, L_DX, L_DY, L_LX, L_LY, L_HEADING, L_LENGTH, L_WIDTH = range(9)
L_AMPLITUDE, L_PULSATION, L_PHASE, L_CX, L_CY, L_RADIUS, L_START_PHASE, L_TURN = range(9, 17)
L_SPEED_LIMIT, L_PRIORITY = 17, 18
N_LP = 19
LI_KIND, LI_ROAD, LI_ID, LI_FORBIDDEN, LI_HAS_LIMIT = range(5)
STRAIGHT, SINE, CIRCULAR = range(3)
# road table RI[road, :]: from node, to node, number of lanes, then the lane ids
R_FROM, R_TO, R_LANES, R_LANE0 = range(4)

# scenario parameters P[:] (float)
(P_DT, P_FRAMES, P_ACC_MAX, P_COMFORT_ACC_MAX, P_COMFORT_ACC_MIN, P_DISTANCE_WANTED, P_TIME_WANTED,
 P_POLITENESS, P_LANE_CHANGE_MIN_ACC_GAIN, P_LANE_CHANGE_MAX_BRAKING, P_LANE_CHANGE_DELAY,
 P_TS0, P_TS1, P_TS2, P_REGULATED, P_REGULATION_EVERY, P_YIELD_LIMIT) = range(17)
N_P = 17
SCENARIO_CODE = {"highway": 0, "highway-far": 0, "intersection": 1, "merge": 2}

# --------------------------------------------------------------------------------------------
# utils.py
# --------------------------------------------------------------------------------------------
JIT = dict(cache=True, error_model="numpy", nogil=True)  # numpy semantics: x/0 = inf, not an error


@njit(**JIT)
def wrap_to_pi(x):
    """utils.wrap_to_pi."""
    return ((x + np.pi) % (2 * np.pi)) - np.pi


@njit(**JIT)
def not_zero(x):
    """utils.not_zero (eps 1e-2)."""
    if abs(x) > 1e-2:
        return x
    elif x >= 0:
        return 1e-2
    return -1e-2


@njit(**JIT)
def clip(x, lo, hi):
    """np.clip on a scalar."""
    return min(max(x, lo), hi)


@njit(**JIT)
def interval_distance(min_a, max_a, min_b, max_b):
    """utils.interval_distance."""
    return min_b - max_a if min_a < min_b else min_a - max_b


@njit(**JIT)
def round_half_even(x):
    """np.round on a scalar (ties to even), as MDPVehicle.speed_to_index uses it."""
    r = np.floor(x)
    d = x - r
    if d > 0.5 or (d == 0.5 and r % 2 == 1):
        r += 1.0
    return r


# --------------------------------------------------------------------------------------------
# road/lane.py: StraightLane, SineLane, CircularLane, from the flat lane table.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def lane_local(LP, LI, lane, px, py):
    """{Straight,Sine,Circular}Lane.local_coordinates -> (longitudinal, lateral)."""
    if LI[lane, LI_KIND] == CIRCULAR:
        dx, dy = px - LP[lane, L_CX], py - LP[lane, L_CY]
        start = LP[lane, L_START_PHASE]
        phi = start + wrap_to_pi(np.arctan2(dy, dx) - start)
        r = np.sqrt(dx * dx + dy * dy)
        turn = LP[lane, L_TURN]
        return turn * (phi - start) * LP[lane, L_RADIUS], turn * (LP[lane, L_RADIUS] - r)
    dx, dy = px - LP[lane, L_SX], py - LP[lane, L_SY]
    s = dx * LP[lane, L_DX] + dy * LP[lane, L_DY]
    r = dx * LP[lane, L_LX] + dy * LP[lane, L_LY]
    if LI[lane, LI_KIND] == SINE:
        r = r - LP[lane, L_AMPLITUDE] * np.sin(LP[lane, L_PULSATION] * s + LP[lane, L_PHASE])
    return s, r


@njit(**JIT)
def lane_position(LP, LI, lane, s, r):
    """{Straight,Sine,Circular}Lane.position(longitudinal, lateral) -> (x, y)."""
    if LI[lane, LI_KIND] == CIRCULAR:
        turn = LP[lane, L_TURN]
        phi = turn * s / LP[lane, L_RADIUS] + LP[lane, L_START_PHASE]
        radius = LP[lane, L_RADIUS] - r * turn
        return LP[lane, L_CX] + radius * np.cos(phi), LP[lane, L_CY] + radius * np.sin(phi)
    if LI[lane, LI_KIND] == SINE:
        r = r + LP[lane, L_AMPLITUDE] * np.sin(LP[lane, L_PULSATION] * s + LP[lane, L_PHASE])
    return (LP[lane, L_SX] + s * LP[lane, L_DX] + r * LP[lane, L_LX],
            LP[lane, L_SY] + s * LP[lane, L_DY] + r * LP[lane, L_LY])


@njit(**JIT)
def lane_heading_at(LP, LI, lane, s):
    """{Straight,Sine,Circular}Lane.heading_at(longitudinal)."""
    if LI[lane, LI_KIND] == CIRCULAR:
        turn = LP[lane, L_TURN]
        return turn * s / LP[lane, L_RADIUS] + LP[lane, L_START_PHASE] + np.pi / 2 * turn
    if LI[lane, LI_KIND] == SINE:
        return LP[lane, L_HEADING] + np.arctan(
            LP[lane, L_AMPLITUDE] * LP[lane, L_PULSATION]
            * np.cos(LP[lane, L_PULSATION] * s + LP[lane, L_PHASE]))
    return LP[lane, L_HEADING]


@njit(**JIT)
def lane_on_lane(LP, lane, s, r, margin):
    """AbstractLane.on_lane(position, longitudinal, lateral, margin)."""
    return (abs(r) <= LP[lane, L_WIDTH] / 2 + margin
            and -VEHICLE_LENGTH <= s < LP[lane, L_LENGTH] + VEHICLE_LENGTH)


@njit(**JIT)
def lane_is_reachable_from(LP, LI, lane, px, py):
    """AbstractLane.is_reachable_from(position)."""
    if LI[lane, LI_FORBIDDEN]:
        return False
    s, r = lane_local(LP, LI, lane, px, py)
    return abs(r) <= 2 * LP[lane, L_WIDTH] and 0 <= s < LP[lane, L_LENGTH] + VEHICLE_LENGTH


@njit(**JIT)
def lane_distance(LP, LI, lane, px, py):
    """AbstractLane.distance(position)."""
    s, r = lane_local(LP, LI, lane, px, py)
    return abs(r) + max(s - LP[lane, L_LENGTH], 0.0) + max(0.0 - s, 0.0)


@njit(**JIT)
def closest_lane(LP, LI, px, py, heading):
    """RoadNetwork.get_closest_lane_index(position, heading): lanes in graph order, first minimum
    of AbstractLane.distance_with_heading (heading_weight 1)."""
    best, best_lane = np.inf, 0
    for lane in range(LP.shape[0]):
        s, r = lane_local(LP, LI, lane, px, py)
        angle = abs(wrap_to_pi(heading - lane_heading_at(LP, LI, lane, s)))
        d = abs(r) + max(s - LP[lane, L_LENGTH], 0.0) + max(0.0 - s, 0.0) + angle
        if d < best:
            best, best_lane = d, lane
    return best_lane


# --------------------------------------------------------------------------------------------
# road/road.py: RoadNetwork.next_lane, Road.neighbour_vehicles.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def next_lane_given_next_road(LP, LI, RI, road, lane_id, next_road, next_id, px, py):
    """RoadNetwork.next_lane_given_next_road -> (next lane id in road, distance)."""
    if RI[road, R_LANES] == RI[next_road, R_LANES]:
        if next_id < 0:
            next_id = lane_id
    else:
        best = np.inf
        for k in range(RI[next_road, R_LANES]):
            d = lane_distance(LP, LI, RI[next_road, R_LANE0 + k], px, py)
            if d < best:
                best, next_id = d, k
    return next_id, lane_distance(LP, LI, RI[next_road, R_LANE0 + next_id], px, py)


@njit(**JIT)
def pop_route(I, b, v):
    """route.pop(0)."""
    n = I[b, v, ROUTE_LEN]
    for k in range(n - 1):
        I[b, v, ROUTE + 2 * k] = I[b, v, ROUTE + 2 * k + 2]
        I[b, v, ROUTE + 2 * k + 1] = I[b, v, ROUTE + 2 * k + 3]
    I[b, v, ROUTE_LEN] = n - 1


@njit(**JIT)
def next_lane(LP, LI, RI, NODE_OUT, I, b, v, current, px, py):
    """RoadNetwork.next_lane(current, route, position): the lane after `current`, following the
    vehicle's route (dropping route[0] once it is the current road) or else the closest lane of
    the next roads; a dead end (no road leaves the node) keeps the current lane."""
    road, lane_id = LI[current, LI_ROAD], LI[current, LI_ID]
    to = RI[road, R_TO]
    next_road, next_id = -1, -1
    if I[b, v, ROUTE_LEN] > 0:
        if I[b, v, ROUTE] == road:
            pop_route(I, b, v)
        if I[b, v, ROUTE_LEN] > 0 and RI[I[b, v, ROUTE], R_FROM] == to:
            next_road, next_id = I[b, v, ROUTE], I[b, v, ROUTE + 1]
    s, _ = lane_local(LP, LI, current, px, py)
    qx, qy = lane_position(LP, LI, current, s, 0.0)
    if next_road < 0:
        if NODE_OUT[to, 0] < 0:  # highway-env: KeyError -> current lane
            return current
        best = np.inf
        for k in range(NODE_OUT.shape[1]):
            candidate = NODE_OUT[to, k]
            if candidate < 0:
                break
            nid, d = next_lane_given_next_road(LP, LI, RI, road, lane_id, candidate, -1, qx, qy)
            if d < best:  # min() keeps the first minimum
                best, next_road, next_id = d, candidate, nid
        return RI[next_road, R_LANE0 + next_id]
    nid, _ = next_lane_given_next_road(LP, LI, RI, road, lane_id, next_road, next_id, qx, qy)
    return RI[next_road, R_LANE0 + nid]


@njit(**JIT)
def neighbour_vehicles(LP, LI, S, I, b, v, lane):
    """Road.neighbour_vehicles(vehicle, lane_index) -> (front slot, rear slot), -1 for none:
    the closest vehicles or objects ahead and behind on `lane` (neighbour_vehicles_connected_lanes
    False: the next and previous lane segments are not searched)."""
    s, _ = lane_local(LP, LI, lane, S[b, v, X], S[b, v, Y])
    front, rear = -1, -1
    s_front, s_rear = 0.0, 0.0
    for u in range(S.shape[1]):
        if u == v or not I[b, u, PRESENT]:
            continue
        s_u, r_u = lane_local(LP, LI, lane, S[b, u, X], S[b, u, Y])
        if not lane_on_lane(LP, lane, s_u, r_u, 1.0):
            continue
        if s <= s_u and (front < 0 or s_u <= s_front):
            front, s_front = u, s_u
        if s_u < s and (rear < 0 or s_u > s_rear):
            rear, s_rear = u, s_u
    return front, rear


@njit(**JIT)
def lane_distance_to(LP, LI, S, I, b, v, u):
    """RoadObject.lane_distance_to(other): along v's current lane."""
    lane = I[b, v, LANE]
    s_u, _ = lane_local(LP, LI, lane, S[b, u, X], S[b, u, Y])
    s_v, _ = lane_local(LP, LI, lane, S[b, v, X], S[b, v, Y])
    return s_u - s_v


# --------------------------------------------------------------------------------------------
# vehicle/controller.py: ControlledVehicle, MDPVehicle.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def follow_road(LP, LI, RI, NODE_OUT, S, I, b, v):
    """ControlledVehicle.follow_road: at the end of the target lane, target the next lane."""
    target = I[b, v, TARGET_LANE]
    s, _ = lane_local(LP, LI, target, S[b, v, X], S[b, v, Y])
    if s > LP[target, L_LENGTH] - VEHICLE_LENGTH / 2:  # AbstractLane.after_end
        I[b, v, TARGET_LANE] = next_lane(LP, LI, RI, NODE_OUT, I, b, v, target, S[b, v, X], S[b, v, Y])


@njit(**JIT)
def steering_control(LP, LI, S, b, v, target):
    """ControlledVehicle.steering_control: lateral position -> heading -> steering cascade."""
    speed, heading = S[b, v, SPEED], S[b, v, HEADING]
    s, r = lane_local(LP, LI, target, S[b, v, X], S[b, v, Y])
    future_heading = lane_heading_at(LP, LI, target, s + speed * TAU_PURSUIT)
    lateral_speed_command = -KP_LATERAL * r
    heading_command = np.arcsin(clip(lateral_speed_command / not_zero(speed), -1.0, 1.0))
    heading_ref = future_heading + clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate_command = KP_HEADING * wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin(clip(S[b, v, LENGTH] / 2 / not_zero(speed) * heading_rate_command, -1.0, 1.0))
    steering = np.arctan(2 * np.tan(slip_angle))
    return clip(steering, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


@njit(**JIT)
def controlled_act(LP, LI, RI, NODE_OUT, S, I, b, v, action):
    """ControlledVehicle.act(action) for IDLE / LANE_LEFT / LANE_RIGHT / None (-1)."""
    follow_road(LP, LI, RI, NODE_OUT, S, I, b, v)
    if action == LANE_LEFT or action == LANE_RIGHT:
        target = I[b, v, TARGET_LANE]
        road = LI[target, LI_ROAD]
        step = 1 if action == LANE_RIGHT else -1
        lane_id = min(max(LI[target, LI_ID] + step, 0), RI[road, R_LANES] - 1)
        candidate = RI[road, R_LANE0 + lane_id]
        if lane_is_reachable_from(LP, LI, candidate, S[b, v, X], S[b, v, Y]):
            I[b, v, TARGET_LANE] = candidate
    steering = steering_control(LP, LI, S, b, v, I[b, v, TARGET_LANE])
    S[b, v, STEERING] = clip(steering, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
    S[b, v, ACCELERATION] = KP_A * (S[b, v, TARGET_SPEED] - S[b, v, SPEED])  # speed_control


@njit(**JIT)
def speed_to_index(P, speed):
    """MDPVehicle.speed_to_index (3 target speeds)."""
    x = (speed - P[P_TS0]) / (P[P_TS2] - P[P_TS0])
    return int(clip(round_half_even(x * 2), 0.0, 2.0))


@njit(**JIT)
def cav_act(LP, LI, RI, NODE_OUT, P, S, I, b, v, action):
    """MDPVehicle.act(meta-action): FASTER/SLOWER move the target speed index from the current
    speed, everything else is ControlledVehicle.act."""
    if action == FASTER or action == SLOWER:
        index = speed_to_index(P, S[b, v, SPEED]) + (1 if action == FASTER else -1)
        index = min(max(index, 0), 2)
        I[b, v, SPEED_INDEX] = index
        S[b, v, TARGET_SPEED] = P[P_TS0 + index]
        controlled_act(LP, LI, RI, NODE_OUT, S, I, b, v, -1)
    else:
        controlled_act(LP, LI, RI, NODE_OUT, S, I, b, v, action)


# --------------------------------------------------------------------------------------------
# vehicle/behavior.py: IDMVehicle (IDM + MOBIL). `me` is the vehicle whose constants are used.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def desired_gap(P, S, b, ego, front):
    """IDMVehicle.desired_gap(ego, front, projected=True)."""
    ab = -P[P_COMFORT_ACC_MAX] * P[P_COMFORT_ACC_MIN]
    c, s = np.cos(S[b, ego, HEADING]), np.sin(S[b, ego, HEADING])
    fc, fs = np.cos(S[b, front, HEADING]), np.sin(S[b, front, HEADING])
    dvx = S[b, ego, SPEED] * c - S[b, front, SPEED] * fc
    dvy = S[b, ego, SPEED] * s - S[b, front, SPEED] * fs
    dv = dvx * c + dvy * s
    speed = S[b, ego, SPEED]
    return P[P_DISTANCE_WANTED] + speed * P[P_TIME_WANTED] + speed * dv / (2 * np.sqrt(ab))


@njit(**JIT)
def idm_acceleration(LP, LI, P, S, I, b, me, ego, front):
    """IDMVehicle.acceleration(ego, front) with me's constants (MOBIL asks it about others);
    0 when there is no ego vehicle or it is an obstacle."""
    if ego < 0 or I[b, ego, KIND] == OBSTACLE:
        return 0.0
    target_speed = S[b, ego, TARGET_SPEED]
    lane = I[b, ego, LANE]
    if LI[lane, LI_HAS_LIMIT]:
        target_speed = clip(target_speed, 0.0, LP[lane, L_SPEED_LIMIT])
    acceleration = P[P_COMFORT_ACC_MAX] * (
        1 - np.power(max(S[b, ego, SPEED], 0.0) / abs(not_zero(target_speed)), S[b, me, DELTA]))
    if front >= 0:
        d = lane_distance_to(LP, LI, S, I, b, ego, front)
        acceleration -= P[P_COMFORT_ACC_MAX] * np.power(desired_gap(P, S, b, ego, front) / not_zero(d), 2)
    return acceleration


@njit(**JIT)
def mobil(LP, LI, P, S, I, b, v, lane):
    """IDMVehicle.mobil(lane_index): is a change to `lane` safe and worth it?"""
    new_preceding, new_following = neighbour_vehicles(LP, LI, S, I, b, v, lane)
    new_following_a = idm_acceleration(LP, LI, P, S, I, b, v, new_following, new_preceding)
    new_following_pred_a = idm_acceleration(LP, LI, P, S, I, b, v, new_following, v)
    if new_following_pred_a < -P[P_LANE_CHANGE_MAX_BRAKING]:
        return False
    old_preceding, old_following = neighbour_vehicles(LP, LI, S, I, b, v, I[b, v, LANE])
    self_pred_a = idm_acceleration(LP, LI, P, S, I, b, v, v, new_preceding)
    if I[b, v, ROUTE_LEN] > 0 and I[b, v, ROUTE + 1] >= 0:  # a route with a lane id at its head
        target_id = LI[I[b, v, TARGET_LANE], LI_ID]
        if np.sign(LI[lane, LI_ID] - target_id) != np.sign(I[b, v, ROUTE + 1] - target_id):
            return False
        elif self_pred_a < -P[P_LANE_CHANGE_MAX_BRAKING]:
            return False
    else:
        self_a = idm_acceleration(LP, LI, P, S, I, b, v, v, old_preceding)
        old_following_a = idm_acceleration(LP, LI, P, S, I, b, v, old_following, v)
        old_following_pred_a = idm_acceleration(LP, LI, P, S, I, b, v, old_following, old_preceding)
        jerk = self_pred_a - self_a + P[P_POLITENESS] * (
            new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
        if jerk < P[P_LANE_CHANGE_MIN_ACC_GAIN]:
            return False
    return True


@njit(**JIT)
def change_lane_policy(LP, LI, RI, P, S, I, b, v):
    """IDMVehicle.change_lane_policy: abort a change another vehicle is also making into the
    same gap (reads others' target lanes as already updated in this act loop), else every
    LANE_CHANGE_DELAY seconds try MOBIL on each side lane (left first)."""
    lane, target = I[b, v, LANE], I[b, v, TARGET_LANE]
    if lane != target:
        if LI[lane, LI_ROAD] == LI[target, LI_ROAD]:
            for u in range(S.shape[1]):
                if (u != v and I[b, u, PRESENT] and I[b, u, KIND] != OBSTACLE
                        and I[b, u, LANE] != target and I[b, u, TARGET_LANE] == target):
                    d = lane_distance_to(LP, LI, S, I, b, v, u)
                    d_star = desired_gap(P, S, b, v, u)
                    if 0 < d < d_star:
                        I[b, v, TARGET_LANE] = lane
                        break
        return
    if not P[P_LANE_CHANGE_DELAY] < S[b, v, TIMER]:  # utils.do_every
        return
    S[b, v, TIMER] = 0.0
    road, lane_id = LI[lane, LI_ROAD], LI[lane, LI_ID]
    for side_id in (lane_id - 1, lane_id + 1):  # RoadNetwork.side_lanes
        if side_id < 0 or side_id >= RI[road, R_LANES]:
            continue
        side = RI[road, R_LANE0 + side_id]
        if not lane_is_reachable_from(LP, LI, side, S[b, v, X], S[b, v, Y]):
            continue
        if abs(S[b, v, SPEED]) < 1:
            continue
        if mobil(LP, LI, P, S, I, b, v, side):
            I[b, v, TARGET_LANE] = side


@njit(**JIT)
def idm_act(LP, LI, RI, NODE_OUT, P, S, I, b, v):
    """IDMVehicle.act: follow the road, MOBIL, steer to the target lane, IDM acceleration against
    the leader in the current lane (and in the target lane while changing), clipped."""
    if I[b, v, CRASHED]:
        return
    follow_road(LP, LI, RI, NODE_OUT, S, I, b, v)
    change_lane_policy(LP, LI, RI, P, S, I, b, v)
    steering = steering_control(LP, LI, S, b, v, I[b, v, TARGET_LANE])
    S[b, v, STEERING] = clip(steering, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)
    front, _ = neighbour_vehicles(LP, LI, S, I, b, v, I[b, v, LANE])
    acceleration = idm_acceleration(LP, LI, P, S, I, b, v, v, front)
    if I[b, v, LANE] != I[b, v, TARGET_LANE]:
        front, _ = neighbour_vehicles(LP, LI, S, I, b, v, I[b, v, TARGET_LANE])
        acceleration = min(acceleration, idm_acceleration(LP, LI, P, S, I, b, v, v, front))
    S[b, v, ACCELERATION] = clip(acceleration, -P[P_ACC_MAX], P[P_ACC_MAX])


# --------------------------------------------------------------------------------------------
# vehicle/kinematics.py and objects.py: the bicycle model and collisions.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def vehicle_step(LP, LI, S, I, b, v, dt):
    """Vehicle.step(dt) (IDMVehicle.step adds the lane-change timer): clip_actions, kinematic
    bicycle model, pending impact, lane re-assignment (on_state_update)."""
    if I[b, v, KIND] == HDV:
        S[b, v, TIMER] += dt
    if I[b, v, CRASHED]:  # clip_actions
        S[b, v, STEERING] = 0.0
        S[b, v, ACCELERATION] = -1.0 * S[b, v, SPEED]
    speed = S[b, v, SPEED]
    if speed > MAX_SPEED:
        S[b, v, ACCELERATION] = min(S[b, v, ACCELERATION], 1.0 * (MAX_SPEED - speed))
    elif speed < MIN_SPEED:
        S[b, v, ACCELERATION] = max(S[b, v, ACCELERATION], 1.0 * (MIN_SPEED - speed))
    beta = np.arctan(1 / 2 * np.tan(S[b, v, STEERING]))
    heading = S[b, v, HEADING]
    S[b, v, X] += speed * np.cos(heading + beta) * dt
    S[b, v, Y] += speed * np.sin(heading + beta) * dt
    if I[b, v, HAS_IMPACT]:
        S[b, v, X] += S[b, v, IMPACT_X]
        S[b, v, Y] += S[b, v, IMPACT_Y]
        I[b, v, CRASHED] = 1
        I[b, v, HAS_IMPACT] = 0
    S[b, v, HEADING] = heading + speed * np.sin(beta) / (S[b, v, LENGTH] / 2) * dt
    S[b, v, SPEED] = speed + S[b, v, ACCELERATION] * dt
    I[b, v, LANE] = closest_lane(LP, LI, S[b, v, X], S[b, v, Y], S[b, v, HEADING])


@njit(**JIT)
def polygon(S, b, v, out):
    """RoadObject.polygon(): the 4 corners and the first again, into out (5, 2)."""
    c, s = np.cos(S[b, v, HEADING]), np.sin(S[b, v, HEADING])
    hl, hw = S[b, v, LENGTH] / 2, S[b, v, WIDTH] / 2
    for k, (lx, ly) in enumerate(((-hl, -hw), (-hl, hw), (hl, hw), (hl, -hw), (-hl, -hw))):
        out[k, 0] = c * lx - s * ly + S[b, v, X]
        out[k, 1] = s * lx + c * ly + S[b, v, Y]


@njit(**JIT)
def project_polygon(poly, nx, ny):
    """utils.project_polygon."""
    lo, hi = np.inf, -np.inf
    for k in range(poly.shape[0]):
        p = poly[k, 0] * nx + poly[k, 1] * ny
        lo, hi = min(lo, p), max(hi, p)
    return lo, hi


@njit(**JIT)
def are_polygons_intersecting(a, b_poly, dax, day, dbx, dby):
    """utils.are_polygons_intersecting (separating axes, with displacement) ->
    (intersecting, will_intersect, translation x, translation y)."""
    intersecting, will_intersect = True, True
    min_distance = np.inf
    axis_x, axis_y = 0.0, 0.0
    for which in range(2):
        poly = a if which == 0 else b_poly
        for e in range(4):
            nx = -poly[e + 1, 1] + poly[e, 1]
            ny = poly[e + 1, 0] - poly[e, 0]
            norm = np.sqrt(nx * nx + ny * ny)
            nx, ny = nx / norm, ny / norm
            min_a, max_a = project_polygon(a, nx, ny)
            min_b, max_b = project_polygon(b_poly, nx, ny)
            if interval_distance(min_a, max_a, min_b, max_b) > 0:
                intersecting = False
            velocity_projection = nx * (dax - dbx) + ny * (day - dby)
            if velocity_projection < 0:
                min_a += velocity_projection
            else:
                max_a += velocity_projection
            distance = interval_distance(min_a, max_a, min_b, max_b)
            if distance > 0:
                will_intersect = False
            if not intersecting and not will_intersect:
                break  # (only the inner loop, as in highway-env)
            if abs(distance) < min_distance:
                min_distance = abs(distance)
                dx = (a[0, 0] + a[1, 0] + a[2, 0] + a[3, 0]) / 4 - (b_poly[0, 0] + b_poly[1, 0] + b_poly[2, 0] + b_poly[3, 0]) / 4
                dy = (a[0, 1] + a[1, 1] + a[2, 1] + a[3, 1]) / 4 - (b_poly[0, 1] + b_poly[1, 1] + b_poly[2, 1] + b_poly[3, 1]) / 4
                if dx * nx + dy * ny > 0:
                    axis_x, axis_y = nx, ny
                else:
                    axis_x, axis_y = -nx, -ny
    if will_intersect:
        return intersecting, True, min_distance * axis_x, min_distance * axis_y
    return intersecting, False, 0.0, 0.0


@njit(**JIT)
def handle_collisions(S, I, b, v, u, dt, poly_a, poly_b):
    """RoadObject.handle_collisions(other, dt) with _is_colliding's circle pre-check: a pending
    impact (applied on the next frame) and crashed flags."""
    dx, dy = S[b, u, X] - S[b, v, X], S[b, u, Y] - S[b, v, Y]
    if np.sqrt(dx * dx + dy * dy) > (S[b, v, DIAGONAL] + S[b, u, DIAGONAL]) / 2 + S[b, v, SPEED] * dt:
        return
    polygon(S, b, v, poly_a)
    polygon(S, b, u, poly_b)
    sv, su = S[b, v, SPEED], S[b, u, SPEED]  # velocity * dt = speed * direction * dt
    intersecting, will_intersect, tx, ty = are_polygons_intersecting(
        poly_a, poly_b, sv * np.cos(S[b, v, HEADING]) * dt, sv * np.sin(S[b, v, HEADING]) * dt,
        su * np.cos(S[b, u, HEADING]) * dt, su * np.sin(S[b, u, HEADING]) * dt)
    if will_intersect:
        if I[b, u, KIND] == OBSTACLE:
            S[b, v, IMPACT_X], S[b, v, IMPACT_Y] = tx, ty
            I[b, v, HAS_IMPACT] = 1
        else:
            S[b, v, IMPACT_X], S[b, v, IMPACT_Y] = tx / 2, ty / 2
            S[b, u, IMPACT_X], S[b, u, IMPACT_Y] = -tx / 2, -ty / 2
            I[b, v, HAS_IMPACT] = 1
            I[b, u, HAS_IMPACT] = 1
    if intersecting:
        I[b, v, CRASHED] = 1
        I[b, u, CRASHED] = 1


# --------------------------------------------------------------------------------------------
# road/regulation.py: RegulatedRoad (the intersection's priority and yielding rules).
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def route_head_lane(RI, LI, I, b, v, k, current):
    """NetworkRoad.position_heading_along_route's _get_route_head_with_id: route element k as a
    lane (a None lane id takes the current lane's id, or 0 if the road has fewer lanes)."""
    road, lane_id = I[b, v, ROUTE + 2 * k], I[b, v, ROUTE + 2 * k + 1]
    if lane_id < 0:
        current_id = LI[current, LI_ID]
        lane_id = current_id if current_id < RI[LI[current, LI_ROAD], R_LANES] else 0
    return RI[road, R_LANE0 + lane_id]


@njit(**JIT)
def predict_along_route(LP, LI, RI, S, I, b, v, t):
    """ControlledVehicle.predict_trajectory_constant_speed at one time t: the position and heading
    t seconds ahead at constant speed along the route (RoadNetwork.position_heading_along_route);
    without a route, along the current lane."""
    current = I[b, v, LANE]
    s0, _ = lane_local(LP, LI, current, S[b, v, X], S[b, v, Y])
    longitudinal = s0 + S[b, v, SPEED] * t
    n = I[b, v, ROUTE_LEN]
    if n > 0:
        k = 0
        lane = route_head_lane(RI, LI, I, b, v, 0, current)
        while n - k > 1 and longitudinal > LP[lane, L_LENGTH]:
            longitudinal -= LP[lane, L_LENGTH]
            k += 1
            lane = route_head_lane(RI, LI, I, b, v, k, current)
    else:  # `self.route or [self.lane_index]`
        lane = current
    px, py = lane_position(LP, LI, lane, longitudinal, 0.0)
    return px, py, lane_heading_at(LP, LI, lane, longitudinal)


@njit(**JIT)
def point_in_rotated_rectangle(px, py, cx, cy, length, width, angle):
    """utils.point_in_rotated_rectangle (it rotates by +angle, as highway-env does)."""
    c, s = np.cos(angle), np.sin(angle)
    dx, dy = px - cx, py - cy
    rx, ry = c * dx - s * dy, s * dx + c * dy
    return -length / 2 <= rx <= length / 2 and -width / 2 <= ry <= width / 2


@njit(**JIT)
def has_corner_inside(c1x, c1y, l1, w1, a1, c2x, c2y, l2, w2, a2):
    """utils.has_corner_inside: a corner, the centre or an edge midpoint of rect 1 inside rect 2."""
    c, s = np.cos(a1), np.sin(a1)
    hl, hw = l1 / 2, w1 / 2
    points = ((-hl, -hw), (-hl, hw), (hl, hw), (hl, -hw), (0.0, 0.0), (-hl, 0.0), (hl, 0.0), (0.0, -hw), (0.0, hw))
    for lx, ly in points:
        px, py = c * lx - s * ly + c1x, s * lx + c * ly + c1y
        if point_in_rotated_rectangle(px, py, c2x, c2y, l2, w2, a2):
            return True
    return False


@njit(**JIT)
def is_conflict_possible(LP, LI, RI, S, I, b, v, u):
    """RegulatedRoad.is_conflict_possible (horizon 3 s, step 0.25 s)."""
    for k in range(1, 12):
        t = 0.25 * k
        x1, y1, h1 = predict_along_route(LP, LI, RI, S, I, b, v, t)
        x2, y2, h2 = predict_along_route(LP, LI, RI, S, I, b, u, t)
        if np.sqrt((x2 - x1) ** 2 + (y2 - y1) ** 2) > S[b, v, LENGTH]:
            continue
        l1, w1 = 1.5 * S[b, v, LENGTH], 0.9 * S[b, v, WIDTH]
        l2, w2 = 1.5 * S[b, u, LENGTH], 0.9 * S[b, u, WIDTH]
        if (has_corner_inside(x1, y1, l1, w1, h1, x2, y2, l2, w2, h2)
                or has_corner_inside(x2, y2, l2, w2, h2, x1, y1, l1, w1, h1)):
            return True
    return False


@njit(**JIT)
def front_distance_to(S, b, v, u):
    """RoadObject.front_distance_to(other)."""
    return (np.cos(S[b, v, HEADING]) * (S[b, u, X] - S[b, v, X])
            + np.sin(S[b, v, HEADING]) * (S[b, u, Y] - S[b, v, Y]))


@njit(**JIT)
def enforce_road_rules(LP, LI, RI, P, S, I, b):
    """RegulatedRoad.enforce_road_rules: end finished yields, then for every pair in conflict the
    vehicle on the lower-priority lane (or the one behind) yields (target speed 0) if it is an
    HDV (CAVs, MDPVehicles, never yield)."""
    n = S.shape[1]
    for v in range(n):
        if I[b, v, PRESENT] and I[b, v, KIND] != OBSTACLE and I[b, v, YIELDING]:
            if I[b, v, YIELD_TIMER] >= P[P_YIELD_LIMIT]:
                S[b, v, TARGET_SPEED] = LP[I[b, v, LANE], L_SPEED_LIMIT]
                I[b, v, YIELDING] = 0
            else:
                I[b, v, YIELD_TIMER] += 1
    for v in range(n - 1):
        if not I[b, v, PRESENT] or I[b, v, KIND] == OBSTACLE:
            continue
        for u in range(v + 1, n):
            if not I[b, u, PRESENT] or I[b, u, KIND] == OBSTACLE:
                continue
            if is_conflict_possible(LP, LI, RI, S, I, b, v, u):
                pv, pu = LP[I[b, v, LANE], L_PRIORITY], LP[I[b, u, LANE], L_PRIORITY]  # respect_priorities
                if pv > pu:
                    yielding = u
                elif pv < pu:
                    yielding = v
                else:
                    yielding = v if front_distance_to(S, b, v, u) > front_distance_to(S, b, u, v) else u
                if I[b, yielding, KIND] == HDV:
                    S[b, yielding, TARGET_SPEED] = 0.0
                    I[b, yielding, YIELDING] = 1
                    I[b, yielding, YIELD_TIMER] = 0


# --------------------------------------------------------------------------------------------
# envs/common/abstract.py AbstractEnv._simulate: the frames of one policy step.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def simulate(LP, LI, RI, NODE_OUT, P, S, I, road_steps, actions, cav_slot, running):
    """AbstractEnv._simulate for every env b with running[b]: per frame, the CAVs' meta-actions
    (first frame only, MultiAgentAction.act in CAV order), Road.act (every vehicle decides, in
    road order), Road.step (RegulatedRoad's rules every P_REGULATION_EVERY frames, Vehicle.step,
    then the pairwise collision checks in road order, vehicles before objects)."""
    n_envs, n_slots = S.shape[0], S.shape[1]
    frames, dt = int(P[P_FRAMES]), P[P_DT]
    poly_a, poly_b = np.empty((5, 2)), np.empty((5, 2))
    for b in range(n_envs):
        if not running[b]:
            continue
        for frame in range(frames):
            if frame == 0:
                for k in range(cav_slot.shape[1]):
                    v = cav_slot[b, k]
                    if I[b, v, PRESENT]:
                        cav_act(LP, LI, RI, NODE_OUT, P, S, I, b, v, actions[b, k])
            for v in range(n_slots):  # Road.act
                if not I[b, v, PRESENT] or I[b, v, KIND] == OBSTACLE:
                    continue
                if I[b, v, KIND] == CAV:
                    cav_act(LP, LI, RI, NODE_OUT, P, S, I, b, v, -1)
                else:
                    idm_act(LP, LI, RI, NODE_OUT, P, S, I, b, v)
            if P[P_REGULATED]:  # RegulatedRoad.step
                road_steps[b] += 1
                if road_steps[b] % int(P[P_REGULATION_EVERY]) == 0:
                    enforce_road_rules(LP, LI, RI, P, S, I, b)
            for v in range(n_slots):  # Road.step
                if I[b, v, PRESENT] and I[b, v, KIND] != OBSTACLE:
                    vehicle_step(LP, LI, S, I, b, v, dt)
            for v in range(n_slots):
                if not I[b, v, PRESENT] or I[b, v, KIND] == OBSTACLE:
                    continue
                for u in range(v + 1, n_slots):
                    if I[b, u, PRESENT]:
                        handle_collisions(S, I, b, v, u, dt, poly_a, poly_b)


# --------------------------------------------------------------------------------------------
# env.py: LiDAR, observations, rewards, arrival, episode end.
# --------------------------------------------------------------------------------------------
@njit(**JIT)
def sector(corner_angle, center_angle, angle, cells, ego_frame):
    """First and last ray (start, end) of the angular sector of an obstacle's 4 corner angles (env._covered_rays):
    ego_frame: the whole sector around the centre direction; else LidarObservation's quirk across +-pi."""
    if ego_frame:
        lo_spread, hi_spread = np.inf, -np.inf
        for k in range(4):
            spread = wrap_to_pi(corner_angle[k] - center_angle)
            lo_spread, hi_spread = min(lo_spread, spread), max(hi_spread, spread)
        start = int(np.floor((center_angle + lo_spread) / angle)) % cells
        end = int(np.floor((center_angle + hi_spread) / angle)) % cells
    else:
        min_angle, max_angle = corner_angle.min(), corner_angle.max()
        if min_angle < -np.pi / 2 and max_angle > np.pi / 2:
            min_angle, max_angle = max_angle, min_angle + 2 * np.pi
        start = int(np.floor(min_angle / angle)) % cells
        end = int(np.floor(max_angle / angle)) % cells
    return start, end


@njit(**JIT)
def lidar(S, I, b, observer, ego_frame, out):
    """env.lidar_scan for one observer (all present solid obstacles but itself), into out (C, 2):
    [distance, relative speed along the ray], unnormalised. ego_frame: rays from the observer's
    heading, whole angular sector of each obstacle (env.py's "ego"); else highway-env's world
    frame and LidarObservation's sector quirk ("world")."""
    cells, max_range = out.shape[0], LIDAR_RANGE
    angle = 2 * np.pi / cells
    heading = S[b, observer, HEADING]
    if ego_frame:
        ox, oy = 0.0, 0.0
        c, s = np.cos(-heading), np.sin(-heading)
    else:
        ox, oy = S[b, observer, X], S[b, observer, Y]
        c, s = 1.0, 0.0
    speed = S[b, observer, SPEED]
    wvx, wvy = speed * np.cos(heading), speed * np.sin(heading)
    ovx, ovy = c * wvx - s * wvy, s * wvx + c * wvy
    best = np.full(cells, np.inf)
    best_speed = np.zeros(cells)
    corner_x, corner_y, corner_angle = np.empty(4), np.empty(4), np.empty(4)
    for u in range(S.shape[1]):
        if u == observer or not I[b, u, PRESENT]:
            continue
        dx, dy = S[b, u, X] - S[b, observer, X], S[b, u, Y] - S[b, observer, Y]
        if ego_frame:  # env._ego_frame
            px, py = c * dx - s * dy, s * dx + c * dy
            obstacle_heading = S[b, u, HEADING] - heading
        else:
            px, py = S[b, u, X], S[b, u, Y]
            obstacle_heading = S[b, u, HEADING]
        uspeed = S[b, u, SPEED]
        wx, wy = uspeed * np.cos(S[b, u, HEADING]), uspeed * np.sin(S[b, u, HEADING])
        rvx, rvy = c * wx - s * wy - ovx, s * wx + c * wy - ovy  # relative velocity
        offx, offy = px - ox, py - oy
        center_distance = np.sqrt(offx * offx + offy * offy)
        if center_distance > max_range:
            continue
        center_angle = np.arctan2(offy, offx) + angle / 2
        center_index = int(np.floor(center_angle / angle)) % cells
        half_l, half_w = S[b, u, LENGTH] / 2, S[b, u, WIDTH] / 2
        hc, hs = np.cos(obstacle_heading), np.sin(obstacle_heading)
        for k, (lx, ly) in enumerate(((-half_l, -half_w), (-half_l, half_w), (half_l, half_w), (half_l, -half_w))):
            corner_x[k] = hc * lx + -hs * ly + px
            corner_y[k] = hs * lx + hc * ly + py
            corner_angle[k] = np.arctan2(corner_y[k] - oy, corner_x[k] - ox) + angle / 2
        start, end = sector(corner_angle, center_angle, angle, cells, ego_frame)
        # utils.distance_to_rect for each ray of the sector
        ux, uy = corner_x[1] - corner_x[0], corner_y[1] - corner_y[0]
        norm = np.sqrt(ux * ux + uy * uy)
        ux, uy = ux / norm, uy / norm
        vx, vy = corner_x[3] - corner_x[0], corner_y[3] - corner_y[0]
        norm = np.sqrt(vx * vx + vy * vy)
        vx, vy = vx / norm, vy / norm
        arx, ary = corner_x[0] - ox, corner_y[0] - oy  # corners a, b, d relative to the origin
        brx, bry = corner_x[1] - ox, corner_y[1] - oy
        drx, dry = corner_x[3] - ox, corner_y[3] - oy
        for k in range(cells):
            if ego_frame:
                covered = (k - start) % cells <= (end - start) % cells
            elif start < end:
                covered = start <= k <= end
            else:
                covered = k >= start or k <= end
            candidate = np.inf
            if covered:
                qx = ox + max_range * np.cos(k * angle) - ox
                qy = oy + max_range * np.sin(k * angle) - oy
                rqu = qx * ux + qy * uy
                rqv = qx * vx + qy * vy
                i1a = (arx * ux + ary * uy) / rqu
                i1b = (brx * ux + bry * uy) / rqu
                i2a = (arx * vx + ary * vy) / rqv
                i2b = (drx * vx + dry * vy) / rqv
                lo1, hi1 = (i1a, i1b) if rqu >= 0 else (i1b, i1a)
                lo2, hi2 = (i2a, i2b) if rqv >= 0 else (i2b, i2a)
                if (interval_distance(lo1, hi1, lo2, hi2) <= 0 and interval_distance(0.0, 1.0, lo1, hi1) <= 0
                        and interval_distance(0.0, 1.0, lo2, hi2) <= 0):
                    entry = lo2 if lo2 > lo1 else lo1
                    candidate = entry * np.sqrt(qx * qx + qy * qy)
            if k == center_index:
                candidate = min(candidate, center_distance - S[b, u, WIDTH] / 2)
            if candidate <= max_range and candidate <= best[k]:  # ties: the later obstacle wins
                best[k] = candidate
                best_speed[k] = rvx * np.cos(k * angle) + rvy * np.sin(k * angle)
    for k in range(cells):
        if np.isfinite(best[k]):
            out[k, 0], out[k, 1] = best[k], best_speed[k]
        else:
            out[k, 0], out[k, 1] = max_range, max_range


# Scenario scalars Q[:] (float), set once per engine.
(Q_CODE, Q_SPEED_HI, Q_LANES, Q_EXIT_DISTANCE, Q_MERGE_X, Q_MERGE_ROAD, Q_MERGE_LANE, Q_W_SPEED,
 Q_W_COL, Q_W_ARR, Q_W_MERGE, Q_R_LO, Q_R_HI, Q_S_LO, Q_S_HI, Q_V2, Q_MAX_STEPS, Q_EGO,
 Q_COMM_RANGE, Q_OBS_TARGET, Q_OBS_SPEED_SCALED) = range(21)
N_Q = 21


@njit(**JIT)
def lmap(v, x0, x1, y0, y1):
    """utils.lmap(v, [x0, x1], [y0, y1])."""
    return y0 + (v - x0) * (y1 - y0) / (x1 - x0)


@njit(**JIT)
def remaining_distance(LP, LI, Q, S, I, b, slot, dest_x, exit_road, target_x, target_y):
    """env.py _remaining(i): [m] to the destination (highway: x, merge: the arrival line,
    intersection: straight line to the arrival point, 0 once past it on the planned exit)."""
    code = int(Q[Q_CODE])
    if code == 0:
        return max(dest_x - S[b, slot, X], 0.0)
    if code == 2:
        return max(Q[Q_MERGE_X] - S[b, slot, X], 0.0)
    lane = I[b, slot, LANE]
    distance = np.sqrt((S[b, slot, X] - target_x) ** 2 + (S[b, slot, Y] - target_y) ** 2)
    if LI[lane, LI_ROAD] == exit_road:
        progress, _ = lane_local(LP, LI, lane, S[b, slot, X], S[b, slot, Y])
        if progress >= Q[Q_EXIT_DISTANCE]:
            return 0.0
    return distance


@njit(**JIT)
def has_arrived(LP, LI, Q, S, I, b, slot, dest_x, exit_road):
    """env.py _arrived(i) for each scenario."""
    code = int(Q[Q_CODE])
    lane = I[b, slot, LANE]
    if code == 0:
        return max(dest_x - S[b, slot, X], 0.0) <= 0.0
    if code == 2:
        return LI[lane, LI_ROAD] == int(Q[Q_MERGE_ROAD]) and S[b, slot, X] >= Q[Q_MERGE_X]
    if LI[lane, LI_ROAD] != exit_road:
        return False
    progress, _ = lane_local(LP, LI, lane, S[b, slot, X], S[b, slot, Y])
    return progress >= Q[Q_EXIT_DISTANCE]


@njit(**JIT)
def merge_cost(Q, S, I, b):
    """highway-env MergeEnv's merging_speed_reward term (env.py _merge_cost): sum over the
    vehicles on the merge lane of (target_speed - speed) / target_speed."""
    total = 0.0
    for u in range(S.shape[1]):
        if I[b, u, PRESENT] and I[b, u, KIND] != OBSTACLE and I[b, u, LANE] == int(Q[Q_MERGE_LANE]):
            total += (S[b, u, TARGET_SPEED] - S[b, u, SPEED]) / S[b, u, TARGET_SPEED]
    return total


@njit(**JIT)
def arrived_reward(Q):
    """env.py arrived_reward(): the normalised max(w_arr, w_speed)."""
    top = max(Q[Q_W_ARR], Q[Q_W_SPEED])
    code = int(Q[Q_CODE])
    if code == 0:
        return lmap(top, Q[Q_W_COL], Q[Q_W_SPEED], 0.0, 1.0)
    if code == 2:
        return lmap(top, Q[Q_W_COL] + Q[Q_W_MERGE], max(Q[Q_W_SPEED], Q[Q_W_ARR]), 0.0, 1.0)
    return top


@njit(**JIT)
def step_reward(LP, LI, Q, S, I, b, slot):
    """env.py _step_reward (v2): the scenario's highway-env reward of one driving CAV."""
    code = int(Q[Q_CODE])
    lane = I[b, slot, LANE]
    s, r = lane_local(LP, LI, lane, S[b, slot, X], S[b, slot, Y])
    on_road = 1.0 if lane_on_lane(LP, lane, s, r, 0.0) else 0.0
    crashed = float(I[b, slot, CRASHED])
    speed = S[b, slot, SPEED]
    if code == 0:  # HighwayEnv._reward, normalised, times on_road
        forward = speed * np.cos(S[b, slot, HEADING])
        scaled = clip(lmap(forward, Q[Q_R_LO], Q[Q_R_HI], 0.0, 1.0), 0.0, 1.0)
        raw = Q[Q_W_SPEED] * scaled + Q[Q_W_COL] * crashed
        return lmap(raw, Q[Q_W_COL], Q[Q_W_SPEED], 0.0, 1.0) * on_road
    if code == 1:  # IntersectionEnv._agent_reward
        scaled = clip(lmap(speed, Q[Q_R_LO], Q[Q_R_HI], 0.0, 1.0), 0.0, 1.0)
        return (Q[Q_W_COL] * crashed + Q[Q_W_SPEED] * scaled) * on_road
    scaled = lmap(speed, Q[Q_R_LO], Q[Q_R_HI], 0.0, 1.0)  # MergeEnv._reward, normalised
    raw = Q[Q_W_SPEED] * scaled + Q[Q_W_COL] * crashed + Q[Q_W_MERGE] * merge_cost(Q, S, I, b)
    return lmap(raw, Q[Q_W_COL] + Q[Q_W_MERGE], max(Q[Q_W_SPEED], Q[Q_W_ARR]), 0.0, 1.0)


@njit(**JIT)
def observe(LP, LI, Q, RAMP, S, I, b, k, slot, remaining, start_remaining, turn, obs, scan):
    """env.py MultiAgentLidarObservation.observe for CAV k: LiDAR / 80, ego features, scenario
    features (OBSERVATIONS: with "speed-scaled" relative speeds / max speed, with "target-speed" the
    target speed last), clipped to [-2, 2] (observation_layout)."""
    lidar(S, I, b, slot, Q[Q_EGO] > 0, scan)
    cells = scan.shape[0]
    for c in range(cells):
        obs[b, k, c] = scan[c, 0] / LIDAR_RANGE
        if Q[Q_OBS_SPEED_SCALED] > 0:  # the "speed-scaled" deviation: / max speed, 0 where nothing is hit
            obs[b, k, cells + c] = scan[c, 1] / Q[Q_SPEED_HI] if scan[c, 0] < LIDAR_RANGE else 0.0
        else:
            obs[b, k, cells + c] = scan[c, 1] / LIDAR_RANGE
    f = 2 * cells
    obs[b, k, f] = S[b, slot, SPEED] / Q[Q_SPEED_HI]
    obs[b, k, f + 1] = np.cos(S[b, slot, HEADING])
    obs[b, k, f + 2] = np.sin(S[b, slot, HEADING])
    obs[b, k, f + 3] = remaining / start_remaining
    code = int(Q[Q_CODE])
    lane = I[b, slot, LANE]
    if code == 0:
        obs[b, k, f + 4] = LI[lane, LI_ID] / max(Q[Q_LANES] - 1, 1.0)
    elif code == 1:
        for t in range(3):
            obs[b, k, f + 4 + t] = 1.0 if turn == t + 1 else 0.0
    else:
        obs[b, k, f + 4] = 1.0 if RAMP[lane] else 0.0
    if Q[Q_OBS_TARGET] > 0:  # the "target-speed" deviation: the last entry
        obs[b, k, obs.shape[2] - 1] = S[b, slot, TARGET_SPEED] / Q[Q_SPEED_HI]
    for c in range(obs.shape[2]):
        obs[b, k, c] = min(max(obs[b, k, c], -2.0), 2.0)


@njit(**JIT)
def comm_mask(Q, S, b, cav_slot, active, out):
    """env.py comm_mask: both CAVs active and within comm_range; diagonal False."""
    n = cav_slot.shape[1]
    for i in range(n):
        for j in range(n):
            vi, vj = cav_slot[b, i], cav_slot[b, j]
            d = np.sqrt((S[b, vi, X] - S[b, vj, X]) ** 2 + (S[b, vi, Y] - S[b, vj, Y]) ** 2)
            out[b, i, j] = i != j and d <= Q[Q_COMM_RANGE] and active[b, i] and active[b, j]


@njit(**JIT)
def finish_step(LP, LI, RI, Q, RAMP, LEAVING, S, I, running, step_count, cav_slot, active, arrived,
                dest_x, exit_road, target_x, target_y, start_remaining, turn,
                obs, rewards, acting, crashed_now, arrived_now, terminated, truncated, comm):
    """What env.py does after the frames of a step, for every env b with running[b]:
    _MultiAgentDriving._simulate (crashes, arrivals, arrived CAVs leave the road), observe,
    _reward (v2 or v1), _is_terminated / _is_truncated, IntersectionEnv._clear_vehicles, then
    CAVParallelEnv.step's active mask and comm_mask."""
    n_envs, n = cav_slot.shape
    scan = np.empty((LIDAR_RAYS, 2))
    code = int(Q[Q_CODE])
    for b in range(n_envs):
        if not running[b]:
            continue
        step_count[b] += 1
        for k in range(n):
            slot = cav_slot[b, k]
            acting[b, k] = active[b, k]
            crashed_now[b, k] = I[b, slot, CRASHED] == 1 and active[b, k]
            arrived_now[b, k] = (active[b, k] and not crashed_now[b, k]
                                 and has_arrived(LP, LI, Q, S, I, b, slot, dest_x[b, k], exit_road[b, k]))
        for k in range(n):
            if arrived_now[b, k]:
                I[b, cav_slot[b, k], PRESENT] = 0
            arrived[b, k] = arrived[b, k] or arrived_now[b, k]
        for k in range(n):  # observations of the CAVs that acted (their last one if they arrived)
            if acting[b, k]:
                slot = cav_slot[b, k]
                remaining = remaining_distance(LP, LI, Q, S, I, b, slot, dest_x[b, k], exit_road[b, k],
                                               target_x[b, k], target_y[b, k])
                observe(LP, LI, Q, RAMP, S, I, b, k, slot, remaining, start_remaining[b, k], turn[b, k], obs, scan)
            else:
                obs[b, k, :] = 0.0
        any_crash, all_done = False, True
        for k in range(n):
            slot = cav_slot[b, k]
            if Q[Q_V2] > 0:
                rewards[b, k] = arrived_reward(Q) if arrived[b, k] else step_reward(LP, LI, Q, S, I, b, slot)
            elif acting[b, k]:  # v1: env.py _raw_weighted_rewards
                r_speed = clip((S[b, slot, SPEED] - Q[Q_S_LO]) / (Q[Q_S_HI] - Q[Q_S_LO]), 0.0, 1.0)
                r_merge = merge_cost(Q, S, I, b) if Q[Q_W_MERGE] != 0 else 0.0
                rewards[b, k] = (Q[Q_W_SPEED] * r_speed + Q[Q_W_COL] * crashed_now[b, k]
                                 + Q[Q_W_ARR] * arrived_now[b, k] + Q[Q_W_MERGE] * r_merge)
            else:
                rewards[b, k] = 0.0
            any_crash = any_crash or crashed_now[b, k]
            all_done = all_done and (arrived[b, k] or not active[b, k])
        terminated[b] = any_crash or all_done
        truncated[b] = step_count[b] >= Q[Q_MAX_STEPS]
        if code == 1:  # IntersectionEnv._clear_vehicles: HDVs near the end of an exit lane
            for u in range(S.shape[1]):
                if not I[b, u, PRESENT] or I[b, u, KIND] != HDV:
                    continue
                lane = I[b, u, LANE]
                s, _ = lane_local(LP, LI, lane, S[b, u, X], S[b, u, Y])
                leaving = LEAVING[LI[lane, LI_ROAD]] and s >= LP[lane, L_LENGTH] - 4 * S[b, u, LENGTH]
                if leaving or I[b, u, ROUTE_LEN] < 0:
                    I[b, u, PRESENT] = 0
        for k in range(n):
            active[b, k] = active[b, k] and not arrived_now[b, k]
        comm_mask(Q, S, b, cav_slot, active, comm)


# --------------------------------------------------------------------------------------------
# env.py's reset (_place_vehicles), draw by draw on the env's numpy Generator (numba draws the
# same numbers from a Generator as numpy does, and advances the same state).
# --------------------------------------------------------------------------------------------
(R_N_CAVS, R_N_HDVS, R_S_LO, R_S_HI, R_ARRIVE, R_V1, R_DELTA_LO, R_DELTA_HI, R_LANE_CHANGE_DELAY,
 R_MIN_GAP, R_OTHER_GAP, R_LENGTH, R_WIDTH, R_DIAGONAL) = range(14)
N_R = 14


@njit(**JIT)
def free_slot(LP, LI, R, S, I, b, n_placed, rng, lanes, low, high):
    """env.py _free_slot: a random (lane, longitudinal) at least MIN_SPAWN_GAP from every vehicle
    placed so far in its lane and 6 m from any other; (-1, 0) after 200 failed tries."""
    for _ in range(200):
        lane = lanes[rng.integers(0, len(lanes))]
        x = rng.uniform(low, high)
        px, py = lane_position(LP, LI, lane, x, 0.0)
        free = True
        for v in range(n_placed):
            gap = np.sqrt((S[b, v, X] - px) ** 2 + (S[b, v, Y] - py) ** 2)
            gap -= R[R_MIN_GAP] if I[b, v, LANE] == lane else R[R_OTHER_GAP]
            if gap < 0:
                free = False
                break
        if free:
            return lane, x
    return -1, 0.0


@njit(**JIT)
def add_vehicle(LP, LI, R, S, I, b, v, kind, lane, longitudinal, speed):
    """RoadObject.make_on_lane / Vehicle(road, position, heading, speed): position and heading
    from the lane, lane index = the closest lane, target lane = that lane, target speed = speed."""
    x, y = lane_position(LP, LI, lane, longitudinal, 0.0)
    heading = lane_heading_at(LP, LI, lane, longitudinal)
    S[b, v, X], S[b, v, Y], S[b, v, HEADING], S[b, v, SPEED] = x, y, heading, speed
    S[b, v, LENGTH], S[b, v, WIDTH], S[b, v, DIAGONAL] = R[R_LENGTH], R[R_WIDTH], R[R_DIAGONAL]
    S[b, v, TARGET_SPEED] = speed
    I[b, v, PRESENT], I[b, v, KIND] = 1, kind
    I[b, v, LANE] = closest_lane(LP, LI, x, y, heading)
    I[b, v, TARGET_LANE] = I[b, v, LANE]
    I[b, v, ROUTE_LEN] = -1


@njit(**JIT)
def add_cav(LP, LI, P, R, S, I, b, v, lane, longitudinal, speed):
    """MDPVehicle(road, position, heading, speed): the target speed snaps to a target speed."""
    add_vehicle(LP, LI, R, S, I, b, v, CAV, lane, longitudinal, speed)
    index = speed_to_index(P, speed)
    I[b, v, SPEED_INDEX] = index
    S[b, v, TARGET_SPEED] = P[P_TS0 + index]


@njit(**JIT)
def add_hdv(LP, LI, R, S, I, b, v, lane, longitudinal, speed, rng):
    """IDMVehicle.make_on_lane + randomize_behavior: timer from the position, DELTA drawn."""
    add_vehicle(LP, LI, R, S, I, b, v, HDV, lane, longitudinal, speed)
    S[b, v, TIMER] = ((S[b, v, X] + S[b, v, Y]) * np.pi) % R[R_LANE_CHANGE_DELAY]
    S[b, v, DELTA] = rng.uniform(R[R_DELTA_LO], R[R_DELTA_HI])


@njit(**JIT)
def copy_route(I, b, v, table, lane, destination):
    """ControlledVehicle.plan_route_to(destination), precomputed per (lane, destination)."""
    n = table[lane, destination, 0]
    I[b, v, ROUTE_LEN] = n
    for k in range(2 * n):
        I[b, v, ROUTE + k] = table[lane, destination, 1 + k]


@njit(**JIT)
def place_highway(LP, LI, P, R, S, I, b, rng, lanes, cav_slot, dest_x):
    """env.py HighwayScenario._place_vehicles: CAVs and HDVs in random order, random lane,
    position and speed; an HDV's target speed is drawn before its DELTA (`self._hdv(...).target_speed
    = uniform(...)` evaluates the right-hand side first)."""
    n_cavs, n_hdvs = int(R[R_N_CAVS]), int(R[R_N_HDVS])
    lo, hi = R[R_S_LO], R[R_S_HI]
    span = max(60.0, 30.0 * (n_cavs + n_hdvs) / len(lanes) * 2)
    order = rng.permutation(n_cavs + n_hdvs)  # kinds = [cav] * n_cavs + [hdv] * n_hdvs, permuted
    k = 0
    for v in range(n_cavs + n_hdvs):
        lane, x = free_slot(LP, LI, R, S, I, b, v, rng, lanes, 50.0, 50.0 + span)
        if lane < 0:
            return False
        speed = rng.uniform(lo, hi)
        if order[v] < n_cavs:
            add_cav(LP, LI, P, R, S, I, b, v, lane, x, speed)
            cav_slot[b, k] = v
            dest_x[b, k] = S[b, v, X] + R[R_ARRIVE]
            k += 1
        else:
            target_speed = rng.uniform(lo, hi)
            add_hdv(LP, LI, R, S, I, b, v, lane, x, speed, rng)
            S[b, v, TARGET_SPEED] = target_speed
    return True


@njit(**JIT)
def place_intersection(LP, LI, P, R, S, I, b, rng, starts, entries, routes, cav_slot, entry, exit_):
    """env.py IntersectionScenario._place_vehicles: CAV k on approach road k % 4 (v2: at starts[k],
    drawn before by env.py's own _v2_starts; v1: 60 m - 15 m per wave +- 2 m), random exit, speed;
    HDVs at a free spot of a random approach road, random exit."""
    n_cavs, n_hdvs = int(R[R_N_CAVS]), int(R[R_N_HDVS])
    lo, hi = R[R_S_LO], R[R_S_HI]
    for k in range(n_cavs):
        e = k % 4
        offset = rng.integers(1, 4)
        if R[R_V1] > 0:
            longitudinal = 60.0 - 15.0 * (k // 4) + rng.uniform(-2.0, 2.0)
        else:
            longitudinal = starts[k]
        speed = rng.uniform((lo + hi) / 2, hi)
        add_cav(LP, LI, P, R, S, I, b, k, entries[e], longitudinal, speed)
        cav_slot[b, k] = k
        entry[b, k], exit_[b, k] = e, (e + offset) % 4
        copy_route(I, b, k, routes, I[b, k, LANE], exit_[b, k])
    for j in range(n_hdvs):
        v = n_cavs + j
        lane, x = free_slot(LP, LI, R, S, I, b, v, rng, entries, 0.0, 95.0)
        if lane < 0:
            return False
        e = 0
        while entries[e] != lane:
            e += 1
        destination = (e + rng.integers(1, 4)) % 4
        add_hdv(LP, LI, R, S, I, b, v, lane, x, rng.uniform((lo + hi) / 2, hi), rng)
        copy_route(I, b, v, routes, I[b, v, LANE], destination)
    return True


@njit(**JIT)
def place_merge(LP, LI, P, R, S, I, b, rng, cav_lanes, cav_low, cav_high, mains, cav_slot):
    """env.py MergeScenario._place_vehicles: CAV slots (ramp, main lane 1, main lane 0, ramp
    further back) at a free spot, slow half of the speed range; HDVs on the main road."""
    n_cavs, n_hdvs = int(R[R_N_CAVS]), int(R[R_N_HDVS])
    lo, hi = R[R_S_LO], R[R_S_HI]
    for k in range(n_cavs):
        lane, x = free_slot(LP, LI, R, S, I, b, k, rng, cav_lanes[k:k + 1], cav_low[k], cav_high[k])
        if lane < 0:
            return False
        add_cav(LP, LI, P, R, S, I, b, k, lane, x, rng.uniform(lo, (lo + hi) / 2))
        cav_slot[b, k] = k
    for j in range(n_hdvs):
        v = n_cavs + j
        lane, x = free_slot(LP, LI, R, S, I, b, v, rng, mains, 0.0, 130.0)
        if lane < 0:
            return False
        add_hdv(LP, LI, R, S, I, b, v, lane, x, rng.uniform(lo, hi), rng)
        S[b, v, TARGET_SPEED] = rng.uniform(lo, hi)
    return True


@njit(**JIT)
def begin_episode(LP, LI, Q, RAMP, S, I, b, cav_slot, active, arrived, dest_x, exit_road, target_x,
                  target_y, start_remaining, turn, obs, comm):
    """The end of env.py _reset and CAVParallelEnv.reset: every CAV active, start distances
    (max(remaining, 1e-6)), first observations, comm_mask."""
    scan = np.empty((LIDAR_RAYS, 2))
    for k in range(cav_slot.shape[1]):
        active[b, k], arrived[b, k] = True, False
        slot = cav_slot[b, k]
        remaining = remaining_distance(LP, LI, Q, S, I, b, slot, dest_x[b, k], exit_road[b, k],
                                       target_x[b, k], target_y[b, k])
        start_remaining[b, k] = max(remaining, 1e-6)
        observe(LP, LI, Q, RAMP, S, I, b, k, slot, remaining, start_remaining[b, k], turn[b, k], obs, scan)
    comm_mask(Q, S, b, cav_slot, active, comm)


# --------------------------------------------------------------------------------------------
# Python side: tables from env.py's road, the reset, state copies, and the batched env.
# --------------------------------------------------------------------------------------------
def _network_tables(network, objects_road):
    """Flat lane/road/node tables of a highway-env RoadNetwork, lanes in graph order (the order
    get_closest_lane_index scans, so ties resolve the same way)."""
    lanes, lane_ids, roads = [], {}, {}
    for _from, to_dict in network.graph.items():
        for _to, lane_list in to_dict.items():
            roads[(_from, _to)] = len(roads)
            for _id, lane in enumerate(lane_list):
                lane_ids[(_from, _to, _id)] = len(lanes)
                lanes.append((_from, _to, _id, lane))
    nodes = sorted({n for key in roads for n in key})
    node_index = {n: i for i, n in enumerate(nodes)}
    LP = np.zeros((len(lanes), N_LP))
    LI = np.zeros((len(lanes), 5), dtype=np.int64)
    for l, (_from, _to, _id, lane) in enumerate(lanes):
        if type(lane) not in (StraightLane, SineLane, CircularLane):
            raise ValueError(f"engine: unsupported lane type {type(lane).__name__}")
        LI[l, LI_ROAD], LI[l, LI_ID] = roads[(_from, _to)], _id
        LI[l, LI_FORBIDDEN] = bool(getattr(lane, "forbidden", False))
        LI[l, LI_HAS_LIMIT] = lane.speed_limit is not None
        LP[l, L_SPEED_LIMIT] = lane.speed_limit if lane.speed_limit is not None else np.nan
        LP[l, L_PRIORITY] = lane.priority
        LP[l, L_LENGTH], LP[l, L_WIDTH] = lane.length, lane.width
        if isinstance(lane, CircularLane):
            LI[l, LI_KIND] = CIRCULAR
            LP[l, [L_CX, L_CY]] = lane.center
            LP[l, L_RADIUS], LP[l, L_START_PHASE], LP[l, L_TURN] = lane.radius, lane.start_phase, lane.direction
        else:
            LI[l, LI_KIND] = SINE if isinstance(lane, SineLane) else STRAIGHT
            LP[l, [L_SX, L_SY]] = lane.start
            LP[l, [L_DX, L_DY]] = lane.direction
            LP[l, [L_LX, L_LY]] = lane.direction_lateral
            LP[l, L_HEADING] = lane.heading
            if isinstance(lane, SineLane):
                LP[l, L_AMPLITUDE], LP[l, L_PULSATION], LP[l, L_PHASE] = lane.amplitude, lane.pulsation, lane.phase
    max_lanes = max(len(ls) for td in network.graph.values() for ls in td.values())
    RI = np.full((len(roads), R_LANE0 + max_lanes), -1, dtype=np.int64)
    for (_from, _to), r in roads.items():
        RI[r, R_FROM], RI[r, R_TO] = node_index[_from], node_index[_to]
        RI[r, R_LANES] = len(network.graph[_from][_to])
        for _id in range(RI[r, R_LANES]):
            RI[r, R_LANE0 + _id] = lane_ids[(_from, _to, _id)]
    max_out = max(len(td) for td in network.graph.values())
    NODE_OUT = np.full((len(nodes), max_out), -1, dtype=np.int64)  # row of -1: a dead end
    for _from, to_dict in network.graph.items():
        for k, _to in enumerate(to_dict):
            NODE_OUT[node_index[_from], k] = roads[(_from, _to)]
    return LP, LI, RI, NODE_OUT, lane_ids, roads


@dataclass
class StepResult:
    """What `BatchedScenario.step` returns (B envs, N CAVs, O observation entries).

    obs (B,N,O) float32       next observations; for envs that finished, the new episode's first
    final_obs (B,N,O)         the observations the step produced (before any automatic reset)
    rewards (B,N)             every CAV's reward (env.py's agent_rewards, arrived CAVs included)
    team_reward (B,)          mean of rewards over the N CAVs
    acting (B,N) bool         CAVs that acted in this step (env.py's agents before the step)
    crashed, arrived (B,N)    crashed / arrived in this step
    terminated, truncated, done (B,)   env.py's episode end (done = either)
    tail_steps (B,), tail_reward       steps an all-arrived episode skipped, each worth tail_reward
    active (B,N), comm_mask (B,N,N)    for the next observations
    episodes                  [(env index, env.py episode_metrics dict)] of the episodes that ended
    """

    obs: np.ndarray
    final_obs: np.ndarray
    rewards: np.ndarray
    team_reward: np.ndarray
    acting: np.ndarray
    crashed: np.ndarray
    arrived: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    done: np.ndarray
    tail_steps: np.ndarray
    tail_reward: float
    active: np.ndarray
    comm_mask: np.ndarray
    episodes: list = field(default_factory=list)


class _EnvBatch:
    """What both batch classes share: the n_envs check, episode numbering and seeds (episode k
    of the batch, counted in the order episodes start, uses episode_seed(k)), reset/restart,
    and the step's input checks. Subclasses define _start_episode(b, seed) and step()."""

    def _init_batch(self, n_envs, seed, episode_seed) -> None:
        if not isinstance(n_envs, (int, np.integer)) or isinstance(n_envs, bool) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        self.n_envs = int(n_envs)
        self.episode_seed = episode_seed or (
            lambda k: int(np.random.SeedSequence([0 if seed is None else seed, k]).generate_state(1)[0]))
        self._episodes_started = 0
        self.episode_index = np.full(self.n_envs, -1, dtype=np.int64)  # number k of each env's episode

    def reset(self, seeds=None) -> np.ndarray:
        """Start an episode in every env (seeds: B ints, else the next episode seeds) -> obs (B,N,O)."""
        if seeds is not None and len(seeds) != self.n_envs:
            raise ValueError(f"reset(seeds=...) needs {self.n_envs} seeds, got {len(seeds)}")
        for b in range(self.n_envs):
            if seeds is None:
                self._next_episode(b)
            else:
                self._start_episode(b, int(seeds[b]))
        return self.obs.copy()

    def _next_episode(self, b: int) -> None:
        """Start the next episode (number k, seed episode_seed(k)) in env b."""
        k = self._episodes_started
        self._episodes_started += 1
        self.episode_index[b] = k
        self._start_episode(b, self.episode_seed(k))

    def restart(self, episode_indices, episodes_started: int) -> np.ndarray:
        """Start episode number episode_indices[b] in env b and continue counting from
        episodes_started (train.py --resume: the run goes on exactly where its checkpoint was)."""
        for b, k in enumerate(episode_indices):
            self.episode_index[b] = int(k)
            self._start_episode(b, self.episode_seed(int(k)))
        self._episodes_started = int(episodes_started)
        return self.obs.copy()

    def _check_step(self, actions, running):
        """step()'s inputs -> ((B, N) int64 actions, inactive CAVs IDLE; (B,) bool running)."""
        actions = np.asarray(actions)
        B, N = self.n_envs, self.n_agents
        running = np.ones(B, dtype=np.bool_) if running is None else np.asarray(running, dtype=np.bool_)
        if running.shape != (B,):
            raise ValueError(f"running must have shape (n_envs,) = {(B,)}, got {running.shape}")
        if actions.shape != (B, N):
            raise ValueError(f"actions must have shape (n_envs, n_agents) = {(B, N)}, got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(f"actions must be integers 0..4 {ACTIONS}, got dtype {actions.dtype}")
        if (actions[self.active] < 0).any() or (actions[self.active] > 4).any():
            raise ValueError(f"actions of active CAVs must be in 0..4 {ACTIONS}")
        return np.where(self.active, actions, IDLE).astype(np.int64), running


class BatchedScenario(_EnvBatch):
    """B copies of one env.py scenario (same overrides as make_env), stepped together.

    Actions are (B, N) integers 0..4; rows of CAVs that are not active are ignored (env.py
    makes them IDLE). Finished envs reset at once with the next episode seed: episode k (counted
    over all envs in the order they start) uses `episode_seed(k)`, by default
    SeedSequence([seed, k]); `reset(seeds=...)` sets the first ones explicitly.
    """

    def __init__(self, scenario: str, n_envs: int, seed: int | None = 0, episode_seed=None,
                 observation_variant: str = "paper", **overrides):
        self._init_batch(n_envs, seed, episode_seed)
        self.observation_variant = observation_variant
        if "render_mode" in overrides or "seed" in overrides:
            raise ValueError("the engine does not render and takes its seed as `seed`; use env.make_env for rendering")
        template = reference.make_env(scenario, **overrides)  # validates scenario and overrides
        template.reset(seed=0)
        self.template = template
        core = template.core
        self.scenario = scenario
        self.config = dict(core.config)
        self.n_agents = self.config["n_cavs"]
        self.n_hdvs = self.config["n_hdvs"]
        self.obs_dim = len(observation_layout(scenario, observation_variant))  # validates the variant
        self.LP, self.LI, self.RI, self.NODE_OUT, self.lane_ids, self.roads = _network_tables(core.road.network, core.road)
        self.objects = [o for o in core.road.objects]
        self.n_slots = self.n_agents + self.n_hdvs + len(self.objects)
        self.seed = seed
        self._build_parameters(core)
        self._build_reset_tables()
        B, N, V = self.n_envs, self.n_agents, self.n_slots
        self.S = np.zeros((B, V, N_FLOAT))
        self.I = np.zeros((B, V, N_INT), dtype=np.int64)
        self.road_steps = np.zeros(B, dtype=np.int64)
        self.step_count = np.zeros(B, dtype=np.int64)
        self.cav_slot = np.zeros((B, N), dtype=np.int64)
        self.active = np.zeros((B, N), dtype=np.bool_)
        self.arrived = np.zeros((B, N), dtype=np.bool_)
        self.dest_x = np.zeros((B, N))
        self.exit_road = np.full((B, N), -1, dtype=np.int64)
        self.target_x, self.target_y = np.zeros((B, N)), np.zeros((B, N))
        self.start_remaining = np.ones((B, N))
        self.turn = np.zeros((B, N), dtype=np.int64)
        self.entry, self.exit = np.zeros((B, N), dtype=np.int64), np.zeros((B, N), dtype=np.int64)
        self.returns = np.zeros((B, N))
        self.team_return = np.zeros(B)
        self.obs = np.zeros((B, N, self.obs_dim), dtype=np.float32)
        self.comm = np.zeros((B, N, N), dtype=np.bool_)
        self.episode_seeds = np.full(B, -1, dtype=np.int64)  # seed of each env's current episode (-1: loaded)
        self.overrides = overrides
        self._mirrors: dict = {}

    # ---- set-up ---------------------------------------------------------------------------
    def _build_parameters(self, core) -> None:
        cfg = self.config
        hdv = reference.IntersectionHDV if self.scenario == "intersection" else IDMVehicle
        self.hdv_class = hdv
        P = np.zeros(N_P)
        P[P_DT] = 1 / cfg["simulation_frequency"]
        P[P_FRAMES] = int(cfg["simulation_frequency"] // cfg["policy_frequency"])
        P[P_ACC_MAX], P[P_COMFORT_ACC_MAX], P[P_COMFORT_ACC_MIN] = hdv.ACC_MAX, hdv.COMFORT_ACC_MAX, hdv.COMFORT_ACC_MIN
        P[P_DISTANCE_WANTED], P[P_TIME_WANTED], P[P_POLITENESS] = hdv.DISTANCE_WANTED, hdv.TIME_WANTED, hdv.POLITENESS
        P[P_LANE_CHANGE_MIN_ACC_GAIN] = hdv.LANE_CHANGE_MIN_ACC_GAIN
        P[P_LANE_CHANGE_MAX_BRAKING] = hdv.LANE_CHANGE_MAX_BRAKING_IMPOSED
        P[P_LANE_CHANGE_DELAY] = hdv.LANE_CHANGE_DELAY
        self.target_speeds = np.linspace(*cfg["speed_range"], 3)
        P[P_TS0:P_TS2 + 1] = self.target_speeds
        if isinstance(core.road, RegulatedRoad):
            P[P_REGULATED] = 1
            P[P_REGULATION_EVERY] = int(1 / P[P_DT] / RegulatedRoad.REGULATION_FREQUENCY)
            P[P_YIELD_LIMIT] = RegulatedRoad.YIELD_DURATION * RegulatedRoad.REGULATION_FREQUENCY
        self.P = P
        Q = np.zeros(N_Q)
        Q[Q_CODE] = SCENARIO_CODE[self.scenario]
        Q[Q_S_LO], Q[Q_S_HI] = cfg["speed_range"]
        Q[Q_SPEED_HI] = cfg["speed_range"][1]
        Q[Q_LANES] = cfg.get("lanes_count", 1)
        Q[Q_W_SPEED], Q[Q_W_COL], Q[Q_W_ARR], Q[Q_W_MERGE] = cfg["reward_weights"]
        Q[Q_R_LO], Q[Q_R_HI] = cfg["reward_speed_range"]
        Q[Q_V2] = cfg["version"] != "v1"
        Q[Q_MAX_STEPS] = cfg["max_steps"]
        Q[Q_EGO] = cfg["lidar_frame"] == "ego"
        Q[Q_COMM_RANGE] = cfg["comm_range"]
        Q[Q_OBS_TARGET] = "target-speed" in self.observation_variant
        Q[Q_OBS_SPEED_SCALED] = "speed-scaled" in self.observation_variant
        if self.scenario == "intersection":
            Q[Q_EXIT_DISTANCE] = core.exit_distance
        if self.scenario == "merge":
            Q[Q_MERGE_X] = reference.MERGE_ARRIVAL_X
            Q[Q_MERGE_ROAD] = self.roads[("c", "d")]
            Q[Q_MERGE_LANE] = self.lane_ids[("b", "c", 2)]
        self.Q = Q
        ramp = {("j", "k"), ("k", "b")}
        self.RAMP = np.array([k[:2] in ramp or k == ("b", "c", 2) for k in self.lane_ids], dtype=np.bool_)
        self.LEAVING = np.array(["il" in f and "o" in t for (f, t) in self.roads], dtype=np.bool_)

    # ---- reset ----------------------------------------------------------------------------
    def _build_reset_tables(self) -> None:
        """Everything env.py's _place_vehicles reads, as arrays for the compiled placement."""
        cfg, hdv = self.config, self.hdv_class
        R = np.zeros(N_R)
        R[R_N_CAVS], R[R_N_HDVS] = cfg["n_cavs"], cfg["n_hdvs"]
        R[R_S_LO], R[R_S_HI] = cfg["speed_range"]
        lo, hi = cfg["speed_range"]
        R[R_ARRIVE] = reference.SCENARIOS[self.scenario].get("arrival_fraction", 0.0) * (lo + hi) / 2 * cfg["max_steps"]
        R[R_V1] = cfg["version"] == "v1"
        R[R_DELTA_LO], R[R_DELTA_HI] = hdv.DELTA_RANGE
        R[R_LANE_CHANGE_DELAY] = hdv.LANE_CHANGE_DELAY
        R[R_MIN_GAP], R[R_OTHER_GAP] = reference.MIN_SPAWN_GAP, 6.0  # env.py _free_slot
        R[R_LENGTH], R[R_WIDTH], R[R_DIAGONAL] = Vehicle.LENGTH, Vehicle.WIDTH, VEHICLE_DIAGONAL
        self.R = R
        ids = self.lane_ids
        if self.scenario in ("highway", "highway-far"):
            self.highway_lanes = np.array([ids[("0", "1", i)] for i in range(cfg["lanes_count"])])
        if self.scenario == "intersection":
            cls = reference.IntersectionScenario  # _v2_starts reads these and np_random off `self`
            self._starts_shim = type("V2Starts", (), {k: getattr(cls, k) for k in ("V2_START", "V2_SPACING", "V2_SAME_ROAD_GAP")})()
            self.entries = np.array([ids[(f"o{e}", f"ir{e}", 0)] for e in range(4)])
            self.exit_roads = np.array([self.roads[(f"il{e}", f"o{e}")] for e in range(4)])
            exit_lanes = [ids[(f"il{e}", f"o{e}", 0)] for e in range(4)]
            self.exit_targets = np.array([lane_position(self.LP, self.LI, l, self.Q[Q_EXIT_DISTANCE], 0.0) for l in exit_lanes])
            # plan_route_to(o{d}) from each lane: [lane] + the roads of the shortest path
            network = self.template.core.road.network
            self.routes = np.zeros((len(ids), 4, 1 + 2 * MAX_ROUTE), dtype=np.int64)
            for (f, t, i), l in ids.items():
                for d in range(4):
                    path = network.shortest_path(t, f"o{d}")
                    route = [(self.roads[(f, t)], i)] + [(self.roads[(path[j], path[j + 1])], -1) for j in range(len(path) - 1)]
                    if len(route) > MAX_ROUTE:
                        raise ValueError(f"engine: routes longer than {MAX_ROUTE} are not supported")
                    self.routes[l, d, 0] = len(route)
                    self.routes[l, d, 1:1 + 2 * len(route)] = np.array(route).ravel()
        if self.scenario == "merge":
            slots = self.MERGE_CAV_SLOTS
            self.merge_cav_lanes = np.array([ids[lane] for lane, _, _ in slots])
            self.merge_cav_low = np.array([low for _, low, _ in slots])
            self.merge_cav_high = np.array([high for _, _, high in slots])
            self.merge_mains = np.array([ids[("a", "b", 0)], ids[("a", "b", 1)]])

    # env.py MergeScenario._place_vehicles' CAV slots: ramp, main lane 1, main lane 0, ramp further back
    MERGE_CAV_SLOTS = [(("j", "k", 0), 90.0, 120.0), (("a", "b", 1), 40.0, 110.0),
                       (("a", "b", 0), 40.0, 110.0), (("j", "k", 0), 40.0, 75.0)]

    def _clear(self, b: int) -> None:
        """An empty road for env b: no vehicles, the road's objects in the last slots."""
        self.S[b], self.I[b] = 0.0, 0
        self.I[b, :, ROUTE_LEN] = -1
        for j, o in enumerate(self.objects):
            v = self.n_agents + self.n_hdvs + j
            self.S[b, v, [X, Y]] = o.position
            self.S[b, v, HEADING], self.S[b, v, SPEED] = o.heading, o.speed
            self.S[b, v, LENGTH], self.S[b, v, WIDTH], self.S[b, v, DIAGONAL] = o.LENGTH, o.WIDTH, o.diagonal
            self.I[b, v, PRESENT], self.I[b, v, KIND] = 1, OBSTACLE
            self.I[b, v, LANE] = self.lane_ids[o.lane_index]
        self.road_steps[b] = self.step_count[b] = 0
        self.returns[b], self.team_return[b] = 0.0, 0.0

    def _intersection_targets(self, b: int) -> None:
        """Per-CAV exit road, arrival point and turn from entry/exit (env.py _arrived/_remaining)."""
        self.exit_road[b] = self.exit_roads[self.exit[b]]
        self.target_x[b], self.target_y[b] = self.exit_targets[self.exit[b]].T
        self.turn[b] = (self.exit[b] - self.entry[b]) % 4

    def _start_episode(self, b: int, seed: int) -> None:
        """env.py reset(seed) for env b: gymnasium's generator for the seed, _place_vehicles, the
        first observations."""
        rng, _ = seeding.np_random(seed)
        self._clear(b)
        self.episode_seeds[b] = seed
        args = (self.LP, self.LI, self.P, self.R, self.S, self.I, b, rng)
        code = int(self.Q[Q_CODE])
        if code == 0:
            placed = place_highway(*args, self.highway_lanes, self.cav_slot, self.dest_x)
        elif code == 1:
            starts = np.zeros(self.n_agents)
            if self.config["version"] != "v1":  # env.py's own _v2_starts, on this generator
                self._starts_shim.np_random = rng
                starts = reference.IntersectionScenario._v2_starts(self._starts_shim, self.n_agents)
            placed = place_intersection(*args, starts, self.entries, self.routes, self.cav_slot, self.entry, self.exit)
            self._intersection_targets(b)
        else:
            placed = place_merge(*args, self.merge_cav_lanes, self.merge_cav_low, self.merge_cav_high,
                                 self.merge_mains, self.cav_slot)
        if not placed:
            raise RuntimeError(f"{self.scenario}: no free spawn slot (seed {seed})")
        begin_episode(self.LP, self.LI, self.Q, self.RAMP, self.S, self.I, b, self.cav_slot, self.active,
                      self.arrived, self.dest_x, self.exit_road, self.target_x, self.target_y,
                      self.start_remaining, self.turn, self.obs, self.comm)

    def _write_route(self, b: int, v: int, route) -> None:
        if route is None:
            self.I[b, v, ROUTE_LEN] = -1
            return
        if len(route) > MAX_ROUTE:
            raise ValueError(f"engine: routes longer than {MAX_ROUTE} are not supported")
        self.I[b, v, ROUTE_LEN] = len(route)
        for k, (road, lane_id) in enumerate(route):
            self.I[b, v, ROUTE + 2 * k], self.I[b, v, ROUTE + 2 * k + 1] = road, lane_id

    # ---- state copy from highway-env (parity checks) ----------------------------------------
    def load_state(self, b: int, env) -> None:
        """Copy the state of an env.py env (CAVParallelEnv or its core) into env b, exactly: every
        vehicle in road order with its dynamics, controller targets, route, IDM constants, lane-change
        timer and yielding state; the CAVs' destinations and the episode counters."""
        core = getattr(env, "core", env)
        if core.scenario != self.scenario:
            raise ValueError(f"load_state: a {core.scenario} env into a {self.scenario} engine")
        self._clear(b)
        on_road = list(core.road.vehicles)
        off_road = [c for c in core.controlled_vehicles if c not in on_road]
        if len(on_road) + len(off_road) > self.n_agents + self.n_hdvs:
            raise ValueError("load_state: more vehicles than the engine has slots (spawned HDVs are not supported)")
        cav_index = {id(c): k for k, c in enumerate(core.controlled_vehicles)}
        for v, vehicle in enumerate(on_road + off_road):
            S, I = self.S[b, v], self.I[b, v]
            S[X], S[Y] = vehicle.position
            S[HEADING], S[SPEED] = vehicle.heading, vehicle.speed
            S[TARGET_SPEED] = vehicle.target_speed
            S[STEERING], S[ACCELERATION] = vehicle.action["steering"], vehicle.action["acceleration"]
            S[LENGTH], S[WIDTH], S[DIAGONAL] = vehicle.LENGTH, vehicle.WIDTH, vehicle.diagonal
            if vehicle.impact is not None:
                S[IMPACT_X], S[IMPACT_Y] = vehicle.impact
                I[HAS_IMPACT] = 1
            I[PRESENT] = vehicle in on_road
            I[LANE], I[TARGET_LANE] = self.lane_ids[tuple(vehicle.lane_index)], self.lane_ids[tuple(vehicle.target_lane_index)]
            I[CRASHED] = vehicle.crashed
            I[YIELDING], I[YIELD_TIMER] = getattr(vehicle, "is_yielding", False), getattr(vehicle, "yield_timer", 0)
            route = None if vehicle.route is None else [
                (self.roads[(r[0], r[1])], -1 if r[2] is None else int(r[2])) for r in vehicle.route]
            self._write_route(b, v, route)
            if id(vehicle) in cav_index:
                k = cav_index[id(vehicle)]
                I[KIND], I[SPEED_INDEX] = CAV, vehicle.speed_index
                self.cav_slot[b, k] = v
            else:
                if not isinstance(vehicle, IDMVehicle):
                    raise ValueError(f"load_state: unsupported vehicle type {type(vehicle).__name__}")
                I[KIND] = HDV
                S[DELTA], S[TIMER] = vehicle.DELTA, vehicle.timer
        N = self.n_agents
        if self.scenario in ("highway", "highway-far"):
            self.dest_x[b] = core.destination_x
        if self.scenario == "intersection":
            self.entry[b], self.exit[b] = core.entry, core.exit
            self._intersection_targets(b)
        self.active[b], self.arrived[b] = core.active, core.arrived
        self.start_remaining[b] = core.start_remaining
        self.step_count[b] = core.step_count
        self.road_steps[b] = getattr(core.road, "steps", 0)
        self.returns[b], self.team_return[b] = 0.0, 0.0
        comm_mask(self.Q, self.S, b, self.cav_slot, self.active, self.comm)

    def has_mirror(self, b: int) -> bool:
        """Is there a mirror of env b's current episode (mirror() was called since it started)?"""
        return self._mirrors.get(b, (None, None, None))[1] == self.episode_seeds[b] >= 0

    def mirror(self, b: int):
        """An env.py env (CAVParallelEnv) holding env b's current state, for code that reads
        highway-env objects (rules.py's privileged policies, rendering): reset with the episode's
        seed (the same vehicles, reset parity) and then overwritten with the engine's state. The
        objects stay the same within an episode, so a caller may keep them (EngineParallelEnv
        refreshes its mirror after every step)."""
        if self.episode_seeds[b] < 0:
            raise ValueError("mirror() needs an episode started by the engine's own reset")
        env, seed, vehicles = self._mirrors.get(b, (None, None, None))
        if env is None:
            env = reference.make_env(self.scenario, **self.overrides)
        if seed != self.episode_seeds[b]:
            env.reset(seed=int(self.episode_seeds[b]))
            vehicles = list(env.core.road.vehicles)
            self._mirrors[b] = (env, int(self.episode_seeds[b]), vehicles)
        lane_keys, road_keys = list(self.lane_ids), list(self.roads)
        network, core = env.core.road.network, env.core
        for v, vehicle in enumerate(vehicles):
            S, I = self.S[b, v], self.I[b, v]
            vehicle.position = np.array([S[X], S[Y]])
            vehicle.heading, vehicle.speed, vehicle.target_speed = float(S[HEADING]), float(S[SPEED]), float(S[TARGET_SPEED])
            vehicle.lane_index, vehicle.target_lane_index = lane_keys[I[LANE]], lane_keys[I[TARGET_LANE]]
            vehicle.lane = network.get_lane(vehicle.lane_index)
            vehicle.crashed = bool(I[CRASHED])
            vehicle.action = {"steering": float(S[STEERING]), "acceleration": float(S[ACCELERATION])}
            vehicle.route = None if I[ROUTE_LEN] < 0 else [
                (*road_keys[I[ROUTE + 2 * k]], None if I[ROUTE + 2 * k + 1] < 0 else int(I[ROUTE + 2 * k + 1]))
                for k in range(I[ROUTE_LEN])]
            if I[KIND] == CAV:
                vehicle.speed_index = int(I[SPEED_INDEX])
            else:
                vehicle.timer, vehicle.DELTA = float(S[TIMER]), float(S[DELTA])
                vehicle.is_yielding, vehicle.yield_timer = bool(I[YIELDING]), int(I[YIELD_TIMER])
        core.road.vehicles = [vehicle for v, vehicle in enumerate(vehicles) if self.I[b, v, PRESENT]]
        core.active, core.arrived = self.active[b].copy(), self.arrived[b].copy()
        core.step_count = int(self.step_count[b])
        core.steps, core.time = int(self.step_count[b] * self.P[P_FRAMES]), float(self.step_count[b])
        if self.P[P_REGULATED]:
            core.road.steps = int(self.road_steps[b])
        env.agents = [a for k, a in enumerate(env.possible_agents) if self.active[b, k]]
        env.comm_mask = self.comm[b].copy()
        return env

    # ---- one step of every env ----------------------------------------------------------------
    def step(self, actions, running=None) -> StepResult:
        """Step the B envs with (B, N) actions; finished envs reset automatically (see StepResult).
        running (B,) bool, optional: only these envs step (the others keep their state and
        report nothing: acting all False, done False)."""
        actions, running = self._check_step(actions, running)
        B, N = self.n_envs, self.n_agents
        simulate(self.LP, self.LI, self.RI, self.NODE_OUT, self.P, self.S, self.I, self.road_steps, actions,
                 self.cav_slot, running)
        rewards = np.zeros((B, N))
        acting, crashed, arrived = (np.zeros((B, N), dtype=np.bool_) for _ in range(3))
        terminated, truncated = np.zeros(B, dtype=np.bool_), np.zeros(B, dtype=np.bool_)
        finish_step(self.LP, self.LI, self.RI, self.Q, self.RAMP, self.LEAVING, self.S, self.I, running,
                    self.step_count, self.cav_slot, self.active, self.arrived, self.dest_x, self.exit_road,
                    self.target_x, self.target_y, self.start_remaining, self.turn, self.obs, rewards, acting,
                    crashed, arrived, terminated, truncated, self.comm)
        team = np.where(running, rewards.mean(axis=1), 0.0)
        self.returns += rewards
        self.team_return += team
        done = (terminated | truncated) & running
        tail_reward = float(arrived_reward(self.Q)) if self.Q[Q_V2] else 0.0
        all_arrived = self.arrived.all(axis=1)
        tail_steps = np.where(done & all_arrived & (self.Q[Q_V2] > 0), self.config["max_steps"] - self.step_count, 0)
        final_obs = self.obs.copy()
        episodes = []
        for b in np.flatnonzero(done):
            tail = tail_steps[b] * tail_reward
            episodes.append((int(b), {
                "arrived_all": bool(all_arrived[b]),
                "collided": bool(any(self.I[b, self.cav_slot[b, k], CRASHED] for k in range(N))),
                "team_return": float(self.team_return[b] + tail),
                "agent_returns": [float(r + tail) for r in self.returns[b]],
                "steps": int(self.step_count[b]),
                "tail_steps": int(tail_steps[b]),
            }))
            self._next_episode(b)
        return StepResult(
            obs=self.obs.copy(), final_obs=final_obs, rewards=rewards, team_reward=team, acting=acting,
            crashed=crashed, arrived=arrived, terminated=terminated, truncated=truncated, done=done,
            tail_steps=tail_steps, tail_reward=tail_reward, active=self.active.copy(), comm_mask=self.comm.copy(),
            episodes=episodes)


# --------------------------------------------------------------------------------------------
# Parity with env.py: step both simulators with the same actions and compare everything.
# --------------------------------------------------------------------------------------------
@dataclass
class Divergence:
    """The first difference between env.py and the engine in one episode."""

    seed: int
    step: int
    what: str  # "reset", "obs", "reward", "acting", "termination", "truncation", "crash", "comm_mask", "metrics"
    detail: str


def compare_episode(scenario: str, seed: int, policy, engine: "BatchedScenario | None" = None,
                    obs_tolerance: float = 1e-5, reward_tolerance: float = 1e-9, on_step=None, **overrides):
    """Play one episode of env.py (seed) and of the engine, started from a copy of env.py's
    reset state, with the actions a policy chooses on env.py (rules.py's reference-policy interface:
    `policy.reset(env, seed)`, `policy.act(env) -> {agent: action}`); compare
    every step's observations (within obs_tolerance), rewards, acting agents, terminations,
    truncations, crashes, comm_mask and the final episode metrics. Also checks that the engine's
    own reset for the seed equals env.py's. `on_step(engine)`, if given, sees the engine before
    each step (tests use it to check that lane changes or yields did happen).
    -> (steps played, Divergence or None, env.py's episode_metrics or None if it diverged)."""
    env = reference.make_env(scenario, **overrides)
    obs, _ = env.reset(seed=seed)
    engine = engine or BatchedScenario(scenario, 1, **overrides)
    engine._start_episode(0, seed)
    own_S, own_I, own_obs = engine.S[0].copy(), engine.I[0].copy(), engine.obs[0].copy()
    engine.load_state(0, env)
    reference_obs = np.stack([obs[a] for a in env.possible_agents])
    if (np.abs(own_S - engine.S[0]).max() > 1e-12 or (own_I != engine.I[0]).any()
            or np.abs(own_obs - reference_obs).max() > obs_tolerance):
        return 0, Divergence(seed, 0, "reset", "the engine's reset differs from env.py's"), None
    agents = env.possible_agents
    policy.reset(env, seed)
    steps = 0
    while env.agents:
        chosen = policy.act(env)
        actions = np.array([[chosen.get(a, IDLE) for a in agents]], dtype=np.int64)
        if on_step is not None:
            on_step(engine)
        o, r, term, trunc, info = env.step(chosen)
        res = engine.step(actions)
        steps += 1
        acting = [i for i, a in enumerate(agents) if a in o]

        def fail(what, detail):
            return steps, Divergence(seed, steps, what, detail), None

        if list(np.flatnonzero(res.acting[0])) != acting:
            return fail("acting", f"env.py {acting}, engine {list(np.flatnonzero(res.acting[0]))}")
        for i in acting:
            a = agents[i]
            gap = np.abs(o[a] - res.final_obs[0, i])
            if gap.max() > obs_tolerance:
                name = reference.observation_layout(scenario)[int(np.argmax(gap))]
                return fail("obs", f"{a}: {name} differs by {gap.max():.3g}")
            if abs(r[a] - res.rewards[0, i]) > reward_tolerance:
                return fail("reward", f"{a}: env.py {r[a]:.9f}, engine {res.rewards[0, i]:.9f}")
            if term[a] != bool(res.terminated[0] or res.arrived[0, i]):
                return fail("termination", f"{a}: env.py {term[a]}")
            if trunc[a] != bool(res.truncated[0] and not (res.terminated[0] or res.arrived[0, i])):
                return fail("truncation", f"{a}: env.py {trunc[a]}")
            engine_crashed = bool(res.crashed[0, i]) or (not res.done[0] and engine.I[0, engine.cav_slot[0, i], CRASHED])
            if info[a]["crashed"] != engine_crashed and not (res.done[0] and info[a]["crashed"]):
                return fail("crash", f"{a}: env.py crashed={info[a]['crashed']}")
        if bool(env.agents) == bool(res.done[0]):
            return fail("termination", f"episode over: env.py {not env.agents}, engine {bool(res.done[0])}")
        if env.agents and (env.comm_mask != res.comm_mask[0]).any():
            return fail("comm_mask", "communication masks differ")
        if not env.agents:
            ours = res.episodes[0][1]
            for key, value in env.episode_metrics.items():
                if np.abs(np.asarray(value, float) - np.asarray(ours[key], float)).max() > reward_tolerance:
                    return fail("metrics", f"{key}: env.py {value}, engine {ours[key]}")
    return steps, None, env.episode_metrics


# --------------------------------------------------------------------------------------------
# The same batched interface over B env.py envs (train.py --backend highway-env, evaluate.py).
# --------------------------------------------------------------------------------------------
class EnvPyBatch(_EnvBatch):
    """B env.py (highway-env) envs behind BatchedScenario's interface: reset() -> (B,N,O) obs,
    step((B,N) actions) -> StepResult, automatic resets with `episode_seed(k)`. It steps the
    envs one after another in this process: the reference simulator, for checks, for rendering
    and for evaluation on highway-env itself."""

    def __init__(self, scenario: str, n_envs: int, seed: int | None = 0, episode_seed=None,
                 observation_variant: str = "paper", **overrides):
        if observation_variant != "paper":
            raise ValueError(f"observation_variant {observation_variant!r} exists on the engine only (backend 'engine'); "
                             f"env.py keeps the paper's observation")
        self._init_batch(n_envs, seed, episode_seed)
        self.envs = [reference.make_env(scenario, **overrides) for _ in range(self.n_envs)]
        self.scenario = scenario
        self.agents = list(self.envs[0].possible_agents)
        self.n_agents = len(self.agents)
        self.obs_dim = len(reference.observation_layout(scenario))
        self.config = dict(self.envs[0].core.config)
        B, N = self.n_envs, self.n_agents
        self.obs = np.zeros((B, N, self.obs_dim), dtype=np.float32)
        self.active = np.zeros((B, N), dtype=np.bool_)
        self.comm = np.zeros((B, N, N), dtype=np.bool_)

    def _start_episode(self, b: int, seed: int) -> None:
        obs, _ = self.envs[b].reset(seed=seed)
        self.obs[b] = np.stack([obs[a] for a in self.agents])
        self.active[b] = True
        self.comm[b] = self.envs[b].comm_mask

    def step(self, actions, running=None) -> StepResult:
        actions, running = self._check_step(actions, running)
        B, N = self.n_envs, self.n_agents
        final_obs = np.zeros_like(self.obs)
        rewards, team = np.zeros((B, N)), np.zeros(B)
        acting, crashed, arrived = (np.zeros((B, N), dtype=np.bool_) for _ in range(3))
        terminated, truncated = np.zeros(B, dtype=np.bool_), np.zeros(B, dtype=np.bool_)
        tail_steps, tail_reward, episodes = np.zeros(B, dtype=np.int64), 0.0, []
        for b, env in enumerate(self.envs):
            if not running[b]:
                continue
            core = env.core
            acting[b] = [a in env.agents for a in self.agents]
            obs, _, _, _, infos = env.step({a: int(actions[b, i]) for i, a in enumerate(self.agents) if acting[b, i]})
            for i, a in enumerate(self.agents):
                if a in obs:
                    final_obs[b, i] = obs[a]
            info = next(iter(infos.values()))
            rewards[b], team[b] = core.agent_rewards, info["team_reward"]
            crashed[b], arrived[b] = core.crashed_now, core.arrived_now
            terminated[b], truncated[b] = core._is_terminated(), core._is_truncated()
            tail_steps[b] = info["tail_steps"]
            tail_reward = core.arrived_reward() if core.config["version"] != "v1" else 0.0
            self.obs[b], self.active[b], self.comm[b] = final_obs[b], env.active_mask, env.comm_mask
            if not env.agents:
                episodes.append((b, dict(env.episode_metrics)))
                self._next_episode(b)
        return StepResult(
            obs=self.obs.copy(), final_obs=final_obs, rewards=rewards, team_reward=team, acting=acting,
            crashed=crashed, arrived=arrived, terminated=terminated, truncated=truncated,
            done=terminated | truncated, tail_steps=tail_steps, tail_reward=tail_reward, active=self.active.copy(),
            comm_mask=self.comm.copy(), episodes=episodes)


BACKENDS = {"engine": BatchedScenario, "highway-env": EnvPyBatch}


def compiled_cache_exists() -> bool:
    """Has numba cached this file's compiled functions (JIT cache=True, in __pycache__/engine.*.nbi)? A fresh
    clone has not: the first run compiles them, about 30-50 s on a 2-core machine, then every run loads them."""
    import glob

    return bool(glob.glob(os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__", "engine.*.nbi")))


def make_batch(backend: str, scenario: str, n_envs: int, seed: int | None = 0, episode_seed=None, **overrides):
    """B envs of a scenario on a backend: "engine" (this file, compiled) or "highway-env" (env.py)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {sorted(BACKENDS)}")
    return BACKENDS[backend](scenario, n_envs, seed=seed, episode_seed=episode_seed, **overrides)


class EngineParallelEnv:
    """One engine env behind env.py's PettingZoo ParallelEnv interface (make_env's): reset(seed),
    step({agent: action}) with the same observations, rewards, flags, infos, comm_mask,
    active_mask and episode_metrics as env.py, so code written for env.py (evaluate.run_episode,
    evaluate.py, rules.py) runs on the engine unchanged. `core` is a mirror() of the state in
    highway-env objects (rules.py's privileged policies read it); rendering needs env.make_env."""

    metadata = {"name": "intnet_cav_engine_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, scenario: str, seed: int | None = None, **overrides):
        self.engine = BatchedScenario(scenario, 1, seed=seed, **overrides)
        self.scenario = scenario
        self.possible_agents = [f"cav_{i}" for i in range(self.engine.n_agents)]
        self.agents: list = []
        paper = self.engine.template.observation_space(self.possible_agents[0])  # env.py's Box, sized for this variant
        self._space = gymnasium.spaces.Box(paper.low.min(), paper.high.max(), shape=(self.engine.obs_dim,), dtype=paper.dtype)
        self._next_seed = seed
        self.comm_mask = np.zeros((self.engine.n_agents,) * 2, dtype=bool)
        self.episode_metrics = None

    def observation_space(self, agent: str):
        return self._space

    def action_space(self, agent: str):
        return self.engine.template.action_space(agent)

    @property
    def active_mask(self) -> np.ndarray:
        return self.engine.active[0].copy()

    @property
    def core(self):
        return self.mirror().core

    def mirror(self):
        return self.engine.mirror(0)

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is None:
            seed, self._next_seed = (self._next_seed if self._next_seed is not None else np.random.SeedSequence().entropy % 2**31), None
        self.engine._start_episode(0, int(seed))
        self.agents = list(self.possible_agents)
        self.comm_mask = self.engine.comm[0].copy()
        self.episode_metrics = None
        return {a: self.engine.obs[0, i].copy() for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict):
        if not self.agents:
            raise ValueError("step() called on a finished episode; call reset() first")
        unknown, missing = set(actions) - set(self.agents), set(self.agents) - set(actions)
        if unknown or missing:
            raise ValueError(f"actions must be given for exactly the active agents {self.agents}; "
                             f"unknown {sorted(unknown)}, missing {sorted(missing)}")
        joint = np.full((1, len(self.possible_agents)), IDLE, dtype=np.int64)
        for i, a in enumerate(self.possible_agents):
            if a in actions:
                action = actions[a]
                if not (isinstance(action, (int, np.integer)) and 0 <= int(action) < 5):
                    raise ValueError(f"action {action!r} for {a} is out of range; valid: integers 0..4 {ACTIONS}")
                joint[0, i] = int(action)
        engine = self.engine
        mirrored = engine.has_mirror(0)
        res = engine.step(joint)
        acting = [a for i, a in enumerate(self.possible_agents) if res.acting[0, i]]
        index = {a: i for i, a in enumerate(self.possible_agents)}
        done = bool(res.done[0])
        observations = {a: res.final_obs[0, index[a]].copy() for a in acting}
        rewards = {a: float(res.rewards[0, index[a]]) for a in acting}
        terminations = {a: bool(res.terminated[0] or res.arrived[0, index[a]]) for a in acting}
        truncations = {a: bool(res.truncated[0] and not terminations[a]) for a in acting}
        crashed = res.crashed[0] if done else engine.I[0, engine.cav_slot[0], CRASHED] == 1
        infos = {a: {"team_reward": float(res.team_reward[0]), "arrived": bool(res.arrived[0, index[a]]),
                     "crashed": bool(crashed[index[a]]), "cav_rewards": res.rewards[0].astype(np.float32),
                     "tail_steps": int(res.tail_steps[0]), "tail_reward": res.tail_reward if res.tail_steps[0] else 0.0}
                 for a in acting}
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        if done:  # (the engine has already started its next episode; reset() replaces it)
            self.episode_metrics = dict(res.episodes[0][1])
            for a in acting:
                infos[a]["episode"] = dict(self.episode_metrics)
            self.comm_mask = np.zeros_like(self.comm_mask)
        else:
            self.comm_mask = res.comm_mask[0].copy()
            if mirrored:  # whoever holds the mirror's highway-env objects sees the new state
                self.mirror()
        return observations, rewards, terminations, truncations, infos

    def close(self):
        pass
