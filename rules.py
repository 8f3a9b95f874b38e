"""Reference policies: the floors and ceilings of every table.

A learned policy only means something next to policies that ignore their inputs (floors) and a
policy that reads the simulator's state (a ceiling). This file holds them all:

  ConstantPolicy     always the same meta-action ("constant:SLOWER", ...)      floor
  RandomPolicy       uniform over the 5 meta-actions ("random")                floor
  HighwayRule, MergeRule, IntersectionRule  privileged, one per scenario ("rule")  ceiling

Privileged rule-based policies, one per scenario: the "ceiling" rows of every table.

A rule reads the whole simulator state through `env.core` (every vehicle's position, speed, lane,
target lane and route), which no learned agent sees; it is what a careful driver with perfect
knowledge of the traffic would do, and what a student compares a learned policy with. Each has
the interface of every reference policy (make_policy at the end of this file):
    policy.reset(env, seed)   once per episode, after env.reset
    policy.act(env) -> {agent: action} for every agent in env.agents
and is run by `python evaluate.py --method rule --scenario S` (or as the rule row of the tables).

  HighwayRule        keep a speed-dependent gap, overtake when an adjacent lane is faster and safe
  MergeRule          the ramp CAV plans its merge, main-road CAVs make room for it
  IntersectionRule   reservations of the conflict area along each route

What the rules must know about the simulator (highway-env 1.12.1, env.py):
  - a CAV is an MDPVehicle: it holds its *target speed* (one of 3 speeds over the speed range,
    e.g. 20 / 25 / 30 m/s) and its *target lane* until told otherwise. It never brakes by
    itself: it rams whatever is ahead. FASTER / SLOWER move the target one speed up / down from
    the speed the vehicle has now; LANE_LEFT / LANE_RIGHT move the target lane by one.
  - one decision per simulated second; a lane change takes 1-2 s, and while it lasts the car
    overlaps both lanes;
  - human-driven vehicles (HDVs) are IDM/MOBIL: they brake for what is in their lane and change
    lane when it pays and looks safe to them (on the merging road they also keep to the lanes'
    20 m/s speed limit, whatever their target speed).

On the highway and the merging road both roads run along +x, so those rules measure gaps in x and
name lanes by their lateral slot round(y / lane width): on the highway slot k is lane k; on the
merging road slot 0 and 1 are the main road's lanes, slot 2 the merge lane ("b", "c", 2), higher
slots the ramp before it.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

ACTIONS = {"LANE_LEFT": 0, "IDLE": 1, "LANE_RIGHT": 2, "FASTER": 3, "SLOWER": 4}
"""action name -> index of highway-env's DiscreteMetaAction (env.py: 0 lane left, 1 idle, 2 lane right,
3 faster, 4 slower): the one table that env.py's agents act with and that train.py and evaluate.py name them by."""
ACTION_NAMES = {v: k for k, v in ACTIONS.items()}

LEFT, IDLE, RIGHT = ACTIONS["LANE_LEFT"], ACTIONS["IDLE"], ACTIONS["LANE_RIGHT"]
FASTER, SLOWER = ACTIONS["FASTER"], ACTIONS["SLOWER"]
LANE_WIDTH = StraightLane.DEFAULT_WIDTH  # [m]
CAR_LENGTH = Vehicle.LENGTH  # [m] the same for every vehicle

# Gap rule: a free gap (bumper to bumper) of at least
#     MIN_GAP + HEADWAY * own speed + CLOSING_TIME * max(0, own speed - other's speed)
# is kept to the vehicle ahead; the same rule, seen from the other car, is asked of the gap behind
# before a lane change. CLOSING_TIME covers the ~2 s a CAV needs to shed 10 m/s (SLOWER only goes
# one speed step down per decision).
MIN_GAP = 4.0  # [m]
HEADWAY = 0.5  # [s]
CLOSING_TIME = 2.0  # [s]
CAV_SPEED_STEP = 5.0  # [m/s] a CAV can shed one speed step per decision


# ------------------------------------------------------------------------------------------
# Reading the scene.
# ------------------------------------------------------------------------------------------
def to_slot(y: float, top: int) -> int:
    """Lateral position y [m] -> lane slot round(y / lane width), at most `top`."""
    return min(int(round(y / LANE_WIDTH)), top)


def lane_slot(vehicle, top: int = 99) -> int:
    """The lane a vehicle is in now, as a slot."""
    return to_slot(vehicle.position[1], top)


def slot_of_lane(vehicle, lane_index, top: int = 99) -> int:
    """The slot of lane `lane_index` where the vehicle is (the lane's centre next to it)."""
    lane = vehicle.road.network.get_lane(lane_index)
    s = lane.local_coordinates(vehicle.position)[0]
    return to_slot(lane.position(s, 0.0)[1], top)


def target_slot(vehicle, top: int = 99) -> int:
    """The lane a vehicle is heading for (its target lane), as a slot."""
    return slot_of_lane(vehicle, vehicle.target_lane_index, top)


def is_cav(vehicle) -> bool:
    """Whether a vehicle is a CAV (MDPVehicle) rather than an HDV (IDM/MOBIL)."""
    return isinstance(vehicle, MDPVehicle)


class Scene:
    """The vehicles on the road, the lanes (slots) each one occupies (the lane it is in and the
    lane it is changing into) and the speed it will keep. Decisions of CAVs taken earlier in the
    same step are added with `claim_lane` / `claim_speed`, so the CAVs deciding later see them
    (two CAVs never pick the same gap at the same time).

    top: the highest slot; the merging road passes 2, so the ramp and the merge lane are one lane.
    """

    def __init__(self, core, top: int = 99):
        self.top = top
        self.vehicles = list(core.road.vehicles)
        self.slots = {id(v): {self.slot(v), self.target(v)} | self.wanted(v) for v in self.vehicles}
        self.speeds = {id(v): speed_of(v) for v in self.vehicles}

    def wanted(self, vehicle) -> set:
        """For an HDV, the adjacent lanes (slots) its MOBIL model would change into now: it may
        begin that lane change at any moment of the coming second, so it counts as in them.
        (MOBIL's own safety check misses vehicles on the next road segment, so HDVs can cut in
        closely where segments meet.)"""
        if not isinstance(vehicle, IDMVehicle):
            return set()
        network = vehicle.road.network
        return {slot_of_lane(vehicle, lane, self.top) for lane in network.side_lanes(vehicle.lane_index)
                if network.get_lane(lane).is_reachable_from(vehicle.position) and vehicle.mobil(lane)}

    def slot(self, vehicle) -> int:
        """The lane the vehicle is in now."""
        return lane_slot(vehicle, self.top)

    def target(self, vehicle) -> int:
        """The lane the vehicle is heading for."""
        return target_slot(vehicle, self.top)

    def claim_lane(self, vehicle, slot: int) -> None:
        """Record that `vehicle` starts changing into `slot` this step."""
        self.slots[id(vehicle)].add(slot)

    def claim_speed(self, vehicle, speed: float) -> None:
        """Record that `vehicle` is given target speed `speed` this step."""
        self.speeds[id(vehicle)] = speed

    def speed(self, vehicle) -> float:
        """The speed the vehicle will keep."""
        return self.speeds[id(vehicle)]

    def in_slot(self, slot: int, ego):
        """The vehicles other than ego that occupy `slot` (now or by their lane change)."""
        return [v for v in self.vehicles if v is not ego and slot in self.slots[id(v)]]

    def ahead(self, ego, slot: int):
        """(free gap [m], vehicle) to the nearest vehicle ahead of ego in slot; (inf, None) if none."""
        x = ego.position[0]
        return min(((v.position[0] - x - CAR_LENGTH, v)
                    for v in self.in_slot(slot, ego) if v.position[0] >= x),
                   key=lambda g: g[0], default=(np.inf, None))

    def behind(self, ego, slot: int):
        """(free gap [m], vehicle) to the nearest vehicle behind ego in slot; (inf, None) if none."""
        x = ego.position[0]
        return min(((x - v.position[0] - CAR_LENGTH, v)
                    for v in self.in_slot(slot, ego) if v.position[0] < x),
                   key=lambda g: g[0], default=(np.inf, None))


def needed_gap(follower_speed: float, leader_speed: float) -> float:
    """The free gap a follower at follower_speed needs behind a leader at leader_speed."""
    return MIN_GAP + HEADWAY * follower_speed + CLOSING_TIME * max(0.0, follower_speed - leader_speed)


def speed_of(vehicle) -> float:
    """Speed a vehicle will keep: for a CAV its commanded target speed if higher than its speed
    now; for an HDV its speed now (an HDV's target_speed is not what it drives: IDM also obeys
    the lane's speed limit and the vehicle ahead)."""
    if is_cav(vehicle):
        return max(vehicle.speed, vehicle.target_speed)
    return vehicle.speed


def safe_speed(ego, scene: Scene, slot: int) -> float:
    """The highest of ego's target speeds that keeps the gap rule to the vehicle ahead in slot
    (the lowest target speed if none does)."""
    gap, leader = scene.ahead(ego, slot)
    for speed in sorted(ego.target_speeds, reverse=True):
        if leader is None or gap >= needed_gap(speed, leader.speed):
            return float(speed)
    return float(min(ego.target_speeds))


def speed_action(vehicle, speed: float) -> int:
    """The meta-action that makes `speed` the vehicle's target speed (or gets closest to it).

    FASTER / SLOWER set the target one step above / below the speed the vehicle has *now*
    (MDPVehicle.act), so the action is chosen from where that lands."""
    want = int(np.argmin(np.abs(vehicle.target_speeds - speed)))
    now = int(vehicle.speed_to_index(vehicle.speed))
    if want == vehicle.speed_index:
        return IDLE
    if want >= now + 1 or (want > vehicle.speed_index and want >= now):
        return FASTER
    return SLOWER


def lane_change_is_safe(ego, scene: Scene, slot: int, speed: float) -> bool:
    """Whether ego (keeping `speed`) fits into `slot`: the gap rule holds ahead of it and, from
    the follower's side, behind it; vehicles already changing into slot count as in it."""
    gap_front, front = scene.ahead(ego, slot)
    gap_rear, rear = scene.behind(ego, slot)
    front_ok = front is None or gap_front >= needed_gap(speed, front.speed)
    rear_ok = rear is None or gap_rear >= needed_gap(scene.speed(rear), speed)
    return front_ok and rear_ok


def is_changing_lane(vehicle, scene: Scene) -> bool:
    """Whether the vehicle is still moving towards another lane (or off its lane's centre)."""
    lateral = vehicle.lane.local_coordinates(vehicle.position)[1]
    return scene.slot(vehicle) != scene.target(vehicle) or abs(lateral) > 0.5


def agent_vehicles(env):
    """(agent name, CAV) for every agent still driving, the front-most first."""
    pairs = [(a, env.core.controlled_vehicles[int(a.split("_")[1])]) for a in env.agents]
    return sorted(pairs, key=lambda pair: -pair[1].position[0])


# ------------------------------------------------------------------------------------------
# Free driving (both scenarios).
# ------------------------------------------------------------------------------------------
def cruise(cav, scene: Scene, lanes) -> int:
    """Free driving on `lanes`: go as fast as is safe in the own lane (`safe_speed`); held back
    by a slower vehicle, move to an adjacent lane where the CAV can go faster and whose gaps
    ahead and behind are safe (`better_lane`); brake first when the own lane is not safe at the
    current target speed, and if even the lowest speed is not safe, escape to an adjacent lane
    that is (`escape_lane`)."""
    here = min(safe_speed(cav, scene, s) for s in {scene.slot(cav), scene.target(cav)})
    if not is_changing_lane(cav, scene):
        if is_trapped(cav, scene):  # even braking to the lowest speed is not enough
            slot = escape_lane(cav, scene, lanes)
        elif cav.target_speed <= here < max(cav.target_speeds):  # held back: overtake?
            slot = better_lane(cav, scene, here, lanes)
        else:  # free, or must brake first
            slot = None
        if slot is not None:
            scene.claim_lane(cav, slot)
            return LEFT if slot < scene.slot(cav) else RIGHT
    scene.claim_speed(cav, here)
    return speed_action(cav, here)


def is_trapped(cav, scene: Scene) -> bool:
    """Whether even the CAV's lowest target speed breaks the gap rule in its lane."""
    gap, leader = scene.ahead(cav, scene.slot(cav))
    return leader is not None and gap < needed_gap(min(cav.target_speeds), leader.speed)


def escape_lane(cav, scene: Scene, lanes):
    """An adjacent lane of `lanes` that the CAV can enter at its lowest speed, the gap rule
    holding ahead and behind; a CAV behind it there is expected to yield (drop one speed step:
    it decides later in the step and sees the claimed lane change). None if there is none."""
    low = float(min(cav.target_speeds))
    for slot in (scene.slot(cav) - 1, scene.slot(cav) + 1):
        if slot not in lanes:
            continue
        gap_front, front = scene.ahead(cav, slot)
        gap_rear, rear = scene.behind(cav, slot)
        rear_speed = 0.0 if rear is None else scene.speed(rear)
        if is_cav(rear):  # it yields
            rear_speed = max(rear_speed - CAV_SPEED_STEP, low)
        if (front is None or gap_front >= needed_gap(low, front.speed)) and \
                (rear is None or gap_rear >= needed_gap(rear_speed, low)):
            return slot
    return None


def better_lane(cav, scene: Scene, here: float, lanes):
    """The adjacent lane (slot, one of `lanes`) where the CAV could drive faster than `here`
    and that it can safely enter at its target speed; None if there is none."""
    best, best_speed = None, here
    for slot in (scene.slot(cav) - 1, scene.slot(cav) + 1):
        if slot not in lanes:
            continue
        speed = safe_speed(cav, scene, slot)
        if speed > best_speed and lane_change_is_safe(cav, scene, slot, cav.target_speed):
            best, best_speed = slot, speed
    return best


class HighwayRule:
    """Highway ceiling: every CAV cruises (`cruise`): as fast as the gap to the vehicle ahead
    allows, overtaking a slower vehicle when an adjacent lane is faster and safe to enter
    (counting vehicles, CAVs included, that are changing into it, and HDVs that MOBIL would move
    into it), braking first whenever its own lane is not safe at its current speed, and escaping
    sideways when even its lowest speed is not safe. The front-most CAV decides first."""

    name = "rule"

    def reset(self, env, seed: int) -> None:
        self.lanes = range(env.core.config["lanes_count"])

    def act(self, env) -> dict:
        scene = Scene(env.core)
        return {agent: cruise(cav, scene, self.lanes) for agent, cav in agent_vehicles(env)}


# ------------------------------------------------------------------------------------------
# Lane merging.
# ------------------------------------------------------------------------------------------
class Plan(NamedTuple):
    """A merger's plan: the speed it drives at and in how many seconds it changes left
    (0: it is changing left now)."""

    merger: object
    speed: float
    time: float


class MergeRule:
    """Merge ceiling (cooperative).

    The ramp CAV (the "merger") decides first. It plans when to merge: of its target speeds and
    the coming decision times at which it is on the merge lane, it picks the pair with the most
    room in main-road lane 1 (everyone predicted at constant speed), drives at that speed, and
    changes left as soon as the gap next to it is safe; at the last decision before the merge
    lane ends it changes left anyway. Main-road CAVs then make room for that plan: a CAV in
    lane 1 that would be in the merger's way moves to lane 0 if that is safe, else speeds up (if
    it will be ahead of the merger) or slows down (if behind). Otherwise they cruise on lanes 0
    and 1 (never into the merge lane, and not into lane 1 while a merger is still to come)."""

    name = "rule"
    RAMP = 2  # slot of the ramp and the merge lane ("b", "c", 2)
    MERGE_LANE = ("b", "c", 2)
    END_MARGIN = 22.0  # [m] a lane change begun later than this before the lane end hits the obstacle

    def reset(self, env, seed: int) -> None:
        lane = env.core.road.network.get_lane(self.MERGE_LANE)
        self.merge_start = lane.start[0]
        self.last_x = lane.end[0] - self.END_MARGIN  # the last x at which to begin the lane change

    def act(self, env) -> dict:
        scene = Scene(env.core, top=self.RAMP)
        cavs = agent_vehicles(env)
        actions, plans = {}, []
        for agent, cav in cavs:
            if scene.slot(cav) == self.RAMP:
                actions[agent], plan = self.merge(cav, scene)
                plans.append(plan)
        for agent, cav in cavs:
            if scene.slot(cav) != self.RAMP:
                actions[agent] = self.make_room(cav, scene, plans)
        return actions

    # ---- the merger -------------------------------------------------------------------------
    def merge(self, cav, scene: Scene):
        """Ramp CAV: (action, Plan). Changes left when on the merge lane and the gap is safe, or
        at its last chance; otherwise sets the speed of its best plan."""
        on_merge_lane = cav.lane_index == self.MERGE_LANE and scene.target(cav) == self.RAMP
        last_chance = cav.position[0] + scene.speed(cav) > self.last_x  # next decision too late
        if on_merge_lane and (last_chance or lane_change_is_safe(cav, scene, 1, cav.target_speed)):
            scene.claim_lane(cav, 1)
            return LEFT, Plan(cav, scene.speed(cav), 0.0)
        speed, t = self.best_plan(cav, scene)
        speed = min(speed, safe_speed(cav, scene, self.RAMP))  # never ram a ramp vehicle ahead
        scene.claim_speed(cav, speed)
        return speed_action(cav, speed), Plan(cav, speed, t)

    def best_plan(self, cav, scene: Scene):
        """(speed, merge time) with the most room in lane 1; the faster and sooner on ties."""
        plans = [(speed, t) for speed in sorted(cav.target_speeds, reverse=True)
                 for t in self.merge_times(cav, speed)]
        return max(plans, key=lambda plan: min(self.room(cav, scene, *plan), 30.0))

    def merge_times(self, cav, speed: float) -> list:
        """Coming decision times [s] (one a second) at which the merger, at `speed`, is on the
        merge lane and not yet past its last chance (the next decision if there is none)."""
        x = cav.position[0]
        times = [float(t) for t in range(1, 15) if self.merge_start <= x + speed * t <= self.last_x]
        return times or [1.0]

    def room(self, merger, scene: Scene, speed: float, t: float) -> float:
        """Room [m] beyond the gap rule in lane 1 next to the merger after t s at `speed`
        (everyone predicted at constant speed); negative: the gap is too small."""
        x = merger.position[0] + speed * t
        return min((self.gap_slack(v.position[0] + scene.speed(v) * t - x, speed, scene.speed(v))
                    for v in scene.in_slot(1, merger)), default=np.inf)

    @staticmethod
    def gap_slack(offset: float, speed: float, other_speed: float) -> float:
        """Free gap minus the gap rule between the merger (at `speed`) and a lane-1 vehicle
        `offset` m ahead of it (behind it if negative)."""
        if offset >= 0:
            return offset - CAR_LENGTH - needed_gap(speed, other_speed)
        return -offset - CAR_LENGTH - needed_gap(other_speed, speed)

    # ---- the main road ----------------------------------------------------------------------
    def make_room(self, cav, scene: Scene, plans) -> int:
        """Main-road CAV: get out of a merger's way (lane 0, or faster / slower), else cruise."""
        # A merger changing left now has claimed lane 1: cruising already keeps clear of it.
        coming = [plan for plan in plans if plan.time > 0]
        in_lane_1 = 1 in (scene.slot(cav), scene.target(cav))
        conflicts = [plan for plan in coming if in_lane_1 and self.offset(cav, scene, plan) is not None]
        if not conflicts:
            return cruise(cav, scene, (0,) if coming else (0, 1))
        if not is_changing_lane(cav, scene) and lane_change_is_safe(cav, scene, 0, cav.target_speed):
            scene.claim_lane(cav, 0)
            return LEFT
        ahead = self.offset(cav, scene, conflicts[0]) >= 0
        speed = max(cav.target_speeds) if ahead else min(cav.target_speeds)
        speed = min(speed, safe_speed(cav, scene, 1))
        scene.claim_speed(cav, speed)
        return speed_action(cav, speed)

    def offset(self, cav, scene: Scene, plan):
        """How far [m] the CAV will be ahead of the merger when it merges (behind if negative),
        if that breaks the gap rule between them; None if the CAV is not in the way."""
        t = plan.time
        offset = (cav.position[0] + scene.speed(cav) * t) - (plan.merger.position[0] + plan.speed * t)
        return offset if self.gap_slack(offset, plan.speed, scene.speed(cav)) < 0 else None


# ------------------------------------------------------------------------------------------
# 4-way intersection.
# ------------------------------------------------------------------------------------------
# IntersectionRule: space-time reservations along each route. How it decides, once per 1 s step:
# 1. Every vehicle's route (approach lane, turn through the box, exit lane) is turned into a
#    dense polyline once per episode, so "s metres along the route" maps to a pose (x, y, heading).
# 2. Human-driven vehicles (HDVs) are predicted along their routes twice: at constant speed, and
#    braking to a stop (they yield to CAVs on higher-priority lanes, RegulatedRoad, even in the
#    middle of the box). Their swept footprints are reserved first: the CAVs keep out of both.
# 3. The CAVs still driving are sorted first-come first-served by their distance to the box.
#    In that order each CAV tries a family of action sequences over the steps left in the
#    episode (two free first actions, then IDLE for d steps, then FASTER), simulated with the
#    same speed dynamics highway-env's MDPVehicle uses. It keeps the sequence that arrives
#    earliest without its (enlarged) footprint overlapping anything reserved so far, and
#    reserves that footprint in turn. A CAV that finds no safe sequence (it is too close and
#    too fast to wait for the CAVs before it) moves to the front of the order, behind only the
#    CAVs ahead of it on its own route, and everybody plans again, so the others make way.
# 4. Only the first action of each chosen sequence is played; the next step plans again from
#    the new state (receding horizon), which absorbs prediction errors.
#
# Actions: 0 LANE_LEFT, 1 IDLE, 2 LANE_RIGHT, 3 FASTER, 4 SLOWER (only 1, 3, 4 are used: the
# intersection has one lane each way).


class _RoutePolyline:
    """A route sampled every STEP metres: s along the route -> (x, y, heading)."""

    STEP = 0.5  # [m]

    def __init__(self, network, route: list) -> None:
        """Sample the lanes of `route` (a list of (from, to, id) lane indexes) end to end."""
        points, headings, self.lane_offset = [], [], {}
        offset = 0.0
        for _from, _to, _id in route:
            lane = network.get_lane((_from, _to, _id if _id is not None else 0))
            self.lane_offset[(_from, _to)] = offset
            s = np.arange(0.0, lane.length, self.STEP)
            points += [lane.position(x, 0.0) for x in s]
            headings += [lane.heading_at(x) for x in s]
            offset += len(s) * self.STEP  # so that sample j is exactly at s = j * STEP
        self.xy = np.array(points)  # (S, 2)
        self.heading = np.array(headings)  # (S,)
        self.length = offset

    def project(self, position: np.ndarray) -> float:
        """s of the route sample nearest to `position` (the vehicle's progress along its route)."""
        return float(np.argmin(np.sum((self.xy - position) ** 2, axis=1)) * self.STEP)

    def pose(self, s: np.ndarray):
        """Arrays of s -> (xy (..., 2), heading (...)): the nearest sample (clipped at the ends)."""
        j = np.clip(np.rint(s / self.STEP).astype(int), 0, len(self.xy) - 1)
        return self.xy[j], self.heading[j]


def _rectangles_overlap(c1, h1, l1, w1, c2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test for two sets of rectangles (broadcast elementwise).

    c: (..., 2) centres, h: headings, l / w: half-lengths / half-widths. True where they overlap.
    """
    d = c2 - c1
    overlap = np.ones(np.broadcast_shapes(d.shape[:-1], np.shape(h1), np.shape(h2)), dtype=bool)
    axes1 = (np.stack([np.cos(h1), np.sin(h1)], -1), np.stack([-np.sin(h1), np.cos(h1)], -1))
    axes2 = (np.stack([np.cos(h2), np.sin(h2)], -1), np.stack([-np.sin(h2), np.cos(h2)], -1))
    for axis in axes1 + axes2:
        r1 = l1 * np.abs(np.sum(axis * axes1[0], -1)) + w1 * np.abs(np.sum(axis * axes1[1], -1))
        r2 = l2 * np.abs(np.sum(axis * axes2[0], -1)) + w2 * np.abs(np.sum(axis * axes2[1], -1))
        overlap &= np.abs(np.sum(d * axis, -1)) <= r1 + r2
    return overlap


class IntersectionRule:
    """Privileged reservation planner for the intersection scenario (see the module docstring)."""

    name = "rule"

    # Safety margins added to a CAV's planned footprint (half-length 2.5 m, half-width 1 m).
    MARGIN_LONG = 1.0  # [m] before and behind, plus MARGIN_TIME * speed
    MARGIN_TIME = 0.15  # [s] of travel at the current speed (more room when fast)
    MARGIN_LAT = 1.0  # [m] each side: covers the heading lag in turns (opposite lanes are 4 m apart)
    CHECK_EVERY = 2  # test footprints every 2nd simulation frame (0.2 s at 10 Hz)
    HOLD_ACTIONS = (IDLE,)  # what a plan does between its first actions and going FASTER
    # Optional extra rule (off): a CAV behind another on its route must, whatever its first
    # action, be able to brake behind it if that one brakes (SLOWER, then LEADER_BRAKE_THEN).
    # Measured on the 100 test seeds it did not pay: N = 4 98% / 1% collision (off: 99% / 0%),
    # N = 8 77% / 4% (off: 87% / 3%); with LEADER_BRAKE_THEN = SLOWER (to a stop) N = 10 fell
    # to 58% arrival on 40 seeds. Replanning every second already keeps followers back.
    FOLLOWERS_KEEP_BRAKING_ROOM = False
    LEADER_BRAKE_THEN = IDLE
    HDV_MODES = ("brake", "constant")  # predictions of each HDV (see _hdv_reservations)

    def reset(self, env, seed: int) -> None:
        """Per episode: build the route polylines of every vehicle (their routes are full now)."""
        core = env.core
        self.core = core
        self.routes = {}  # id(vehicle) -> _RoutePolyline
        for v in core.road.vehicles:
            self.routes[id(v)] = _RoutePolyline(core.road.network, list(v.route))
        self.frequency = int(core.config["simulation_frequency"])
        self.dt = 1.0 / self.frequency
        self.target_speeds = np.array(core.controlled_vehicles[0].target_speeds, dtype=float)
        self.kp_a = core.controlled_vehicles[0].KP_A
        # s along each CAV's route at which it arrives, and at which it enters the box.
        self.arrive_s, self.box_s = [], []
        for i, v in enumerate(core.controlled_vehicles):
            route = self.routes[id(v)]
            exit_lane = (f"il{core.exit[i]}", f"o{core.exit[i]}")
            self.arrive_s.append(route.lane_offset[exit_lane] + core.exit_distance)
            self.box_s.append(route.lane_offset[(f"o{core.entry[i]}", f"ir{core.entry[i]}")]
                              + core.road.network.get_lane(v.route[0]).length)

    # ---- the decision ---------------------------------------------------------------------
    def act(self, env) -> dict:
        """One action per driving CAV: the first action of its reserved plan (see the docstring)."""
        core = self.core
        steps_left = max(int(core.config["max_steps"]) - int(core.step_count), 1)
        driving = [int(a.split("_")[1]) for a in env.agents]
        progress = {i: self.routes[id(core.controlled_vehicles[i])].project(
            core.controlled_vehicles[i].position) for i in driving}
        hdv_reservations = self._hdv_reservations(steps_left)
        leaders = self._leaders(driving, progress)
        # First come, first served: the CAV closest to (or furthest into) the box plans first.
        order = sorted(driving, key=lambda i: (self.box_s[i] - progress[i], i))
        promoted = set()
        while True:
            reserved = list(hdv_reservations)
            chosen, stuck = {}, None
            self.footprints = {}  # CAV index -> its reserved footprint (for inspection)
            for i in order:
                actions, footprint, safe = self._plan(i, progress[i], steps_left, reserved)
                if not safe and i not in promoted and order[0] != i:
                    stuck = i
                    break
                chosen[i] = actions[0]
                reserved.append(footprint)
                self.footprints[i] = footprint
                # Its followers must also be able to stop behind it if it brakes as hard as it can.
                followers = {j for j in driving if i in leaders[j]}
                if followers and self.FOLLOWERS_KEEP_BRAKING_ROOM:
                    reserved.append(self._braking_footprint(i, progress[i], steps_left, followers))
            if stuck is None:
                break
            # Let the CAV that cannot wait go first (behind the CAVs ahead of it on its own
            # route, which it cannot pass), and everybody plans again.
            promoted.add(stuck)
            ahead = [j for j in order if j in leaders[stuck]]
            order = ahead + [stuck] + [j for j in order if j != stuck and j not in ahead]
        return {f"cav_{i}": int(chosen[i]) for i in driving}

    def _leaders(self, driving: list, progress: dict) -> dict:
        """CAV index -> the CAVs ahead of it on its own route (within 1.5 m of its polyline)."""
        core = self.core
        leaders = {i: set() for i in driving}
        for i in driving:
            route = self.routes[id(core.controlled_vehicles[i])]
            for j in driving:
                if j == i:
                    continue
                position = core.controlled_vehicles[j].position
                s_j = route.project(position)
                off_route = np.linalg.norm(route.pose(np.array(s_j))[0] - position)
                if off_route < 1.5 and s_j > progress[i]:
                    leaders[i].add(j)
        return leaders

    def _braking_footprint(self, i: int, s0: float, steps_left: int, only: set) -> dict:
        """Footprint of CAV i braking (SLOWER, then LEADER_BRAKE_THEN), checked by its followers
        only (`only`): each must be able to brake behind it from its next step on."""
        v = self.core.controlled_vehicles[i]
        plan = np.full((1, steps_left), self.LEADER_BRAKE_THEN)
        plan[0, 0] = SLOWER
        s, _ = self._rollout(s0, v.speed, v.target_speed, plan)
        xy, heading = self.routes[id(v)].pose(s[0])
        return {"xy": xy, "heading": heading, "present": np.ones(len(xy), dtype=bool),
                "ignore": None, "only": only}

    # ---- one CAV --------------------------------------------------------------------------
    def _plan(self, i: int, s0: float, steps_left: int, reserved: list):
        """Best plan of CAV i against the footprints reserved so far.

        Returns (action sequence, its footprint for the reservation list, whether it is safe).
        Safe plans are ranked by arrival step (earliest first), then by how far they get;
        if none is safe, the one whose first overlap comes latest is taken.
        """
        v = self.core.controlled_vehicles[i]
        plans = self._candidate_plans(steps_left)  # (P, H)
        s, speed = self._rollout(s0, v.speed, v.target_speed, plans)  # (P, T) each
        present, first_arrival_step = self._presence(i, s)
        xy, heading = self.routes[id(v)].pose(s)
        applies = [r for r in reserved if not (r.get("ignore") and i in r["ignore"])]
        # First frame (if any) at which each plan's footprint meets a reserved footprint.
        first_hit = self._first_overlap(xy, heading, speed, present,
                                        [r for r in applies if r.get("only") is None])
        # Behind a CAV that could brake hard: whatever the first action, braking from the next
        # step on must keep this CAV clear of the leader braking from now (replanning each step
        # then keeps it safe whatever the leader does).
        braking = [r for r in applies if r.get("only") is not None and i in r["only"]]
        if braking:
            firsts = np.array([FASTER, IDLE, SLOWER])
            emergency = np.full((3, steps_left), SLOWER)
            emergency[:, 0] = firsts
            se, ve = self._rollout(s0, v.speed, v.target_speed, emergency)
            pe, _ = self._presence(i, se)
            xe, he = self.routes[id(v)].pose(se)
            hit_e = self._first_overlap(xe, he, ve, pe, braking)
            for a, hit in zip(firsts, hit_e):
                first_hit = np.where(plans[:, 0] == a, np.minimum(first_hit, hit), first_hit)
        safe = ~np.isfinite(first_hit)
        if safe.any():
            final = s[:, -1]
            key = np.where(safe, first_arrival_step * 1e4 - np.minimum(final, 1e3), np.inf)
        else:
            key = -first_hit  # latest first overlap
        best = int(np.argmin(key))
        footprint = {"xy": xy[best], "heading": heading[best], "present": present[best], "ignore": None}
        return plans[best], footprint, bool(safe.any())

    def _presence(self, i: int, s: np.ndarray):
        """(P, T) bool: CAV i still on the road at each frame (it is removed at the end of the
        step in which it passes its arrival point), and (P,) the step of arrival (10**6: none)."""
        arrived_frame = s >= self.arrive_s[i]
        step_of = np.arange(s.shape[1]) // self.frequency  # step index of every frame
        first_arrival_step = np.where(arrived_frame.any(1), step_of[np.argmax(arrived_frame, 1)], 10**6)
        return step_of[None, :] <= first_arrival_step[:, None], first_arrival_step

    def _first_overlap(self, xy, heading, speed, present, reserved: list) -> np.ndarray:
        """(P,) first frame at which each planned footprint (enlarged by the margins) overlaps
        one of `reserved` (inf: never). Tested every CHECK_EVERY frames; a cheap distance test
        first, the exact rectangle test only where the two are close."""
        half_length = 2.5 + self.MARGIN_LONG + self.MARGIN_TIME * speed
        half_width = 1.0 + self.MARGIN_LAT
        first_hit = np.full(xy.shape[0], np.inf)
        check = np.arange(0, xy.shape[1], self.CHECK_EVERY)
        for r in reserved:
            t = check[check < r["xy"].shape[0]]
            near = np.sum((xy[:, t] - r["xy"][None, t]) ** 2, -1) < (half_length[:, t] + 2.5 + 2.5) ** 2
            near &= present[:, t] & r["present"][None, t]
            if not near.any():
                continue
            p_idx, t_idx = np.nonzero(near)
            tt = t[t_idx]
            hit = _rectangles_overlap(
                xy[p_idx, tt], heading[p_idx, tt], half_length[p_idx, tt], half_width,
                r["xy"][tt], r["heading"][tt], 2.5, 1.0,
            )
            if hit.any():
                np.minimum.at(first_hit, p_idx[hit], tt[hit].astype(float))
        return first_hit

    def _candidate_plans(self, steps_left: int) -> np.ndarray:
        """(P, H) action sequences: 2 free first actions, then HOLD for d steps, then FASTER."""
        h = steps_left
        plans = set()
        for prefix in itertools.product((FASTER, IDLE, SLOWER), repeat=min(2, h)):
            for hold in self.HOLD_ACTIONS:
                for d in range(0, h - len(prefix) + 1):
                    plans.add(prefix + (hold,) * d + (FASTER,) * (h - len(prefix) - d))
        return np.array(sorted(plans), dtype=int)

    def _rollout(self, s0: float, v0: float, target0: float, plans: np.ndarray):
        """Simulate MDPVehicle's speed along its route for every plan at once.

        Each step the meta-action sets the target speed as MDPVehicle.act does: FASTER / SLOWER
        move one index from the speed index *closest to the current speed*, IDLE keeps the
        target. Each simulation frame: s += v dt, then v += KP_A (target - v) dt.
        Returns s and v, (P, H * frequency) each, at the end of every frame.
        """
        ts = self.target_speeds
        n_plans, horizon = plans.shape
        s = np.full(n_plans, s0, dtype=float)
        v = np.full(n_plans, v0, dtype=float)
        target = np.full(n_plans, target0, dtype=float)
        s_out, v_out = [], []
        for k in range(horizon):
            index = np.clip(np.rint((v - ts[0]) / (ts[-1] - ts[0]) * (len(ts) - 1)), 0, len(ts) - 1)
            a = plans[:, k]
            target = np.where(a == FASTER, ts[np.minimum(index + 1, len(ts) - 1).astype(int)], target)
            target = np.where(a == SLOWER, ts[np.maximum(index - 1, 0).astype(int)], target)
            for _ in range(self.frequency):
                s = s + v * self.dt
                v = v + self.kp_a * (target - v) * self.dt
                s_out.append(s)
                v_out.append(v)
        return np.stack(s_out, 1), np.stack(v_out, 1)

    # ---- the HDVs -------------------------------------------------------------------------
    def _hdv_reservations(self, steps_left: int) -> list:
        """Footprints of the HDVs, one per HDV and mode of HDV_MODES (a way it may drive next):

        - "brake": braking to a stop at IDM's hardest deceleration (ACC_MAX): an HDV yields
          (RegulatedRoad sets its target speed to 0, even in the middle of the box) or brakes
          for a car ahead;
        - "constant": at constant speed (what RegulatedRoad itself predicts);
        - "accelerate": IDM free-road acceleration to the lane's speed limit (after a yield its
          target speed is reset to it). Off by default: on the 100 test seeds it made the CAVs
          wait so long that arrival fell from 99% to 94%, with no collision saved.
        An HDV directly behind a CAV in the same lane follows it (IDM keeps its gap), so that
        CAV ignores it; every other CAV must keep clear of all of them.
        """
        core = self.core
        cavs = set(map(id, core.controlled_vehicles))
        n_frames = steps_left * self.frequency
        out = []
        for h in core.road.vehicles:
            if id(h) in cavs:
                continue
            route = self.routes.get(id(h))
            if route is None:  # not on the road at reset (cannot happen: no spawning)
                continue
            s0 = route.project(h.position)
            behind_of = {
                i for i, c in enumerate(core.controlled_vehicles)
                if core.active[i] and c.lane_index == h.lane_index
                and h.lane.local_coordinates(h.position)[0] < h.lane.local_coordinates(c.position)[0]
            }
            limit = h.lane.speed_limit or 10.0
            for mode in self.HDV_MODES:
                s, v, xs = s0, h.speed, []
                for _ in range(n_frames):
                    s += v * self.dt
                    if mode == "brake":
                        v = max(v - h.ACC_MAX * self.dt, 0.0)
                    elif mode == "accelerate":
                        v += h.COMFORT_ACC_MAX * (1 - (max(v, 0) / limit) ** h.DELTA) * self.dt
                    xs.append(s)
                xs = np.array(xs)
                xy, heading = route.pose(xs)
                out.append({"xy": xy, "heading": heading, "present": xs < route.length - 1.0,
                            "ignore": behind_of or None})
        return out


# ----------------------------------------------------------------------------------------------
# The floors (a constant action, a random one) and the one factory evaluate.py plays them all by
#     policy.reset(env, seed)   once per episode, after env.reset (seeds its own randomness)
#     policy.act(env) -> {agent: action} for every agent in env.agents
# ----------------------------------------------------------------------------------------------
class ConstantPolicy:
    """The same meta-action for every CAV at every step (a floor: it reads nothing)."""

    def __init__(self, action: str):
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r}; valid: {sorted(ACTIONS)}")
        self.action = ACTIONS[action]
        self.name = f"constant:{action}"

    def reset(self, env, seed: int) -> None:
        pass

    def act(self, env) -> dict:
        return {a: self.action for a in env.agents}


class RandomPolicy:
    """Uniformly random meta-actions, drawn from the episode's own seed (a floor)."""

    name = "random"

    def reset(self, env, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, env) -> dict:
        return {a: int(self.rng.integers(len(ACTIONS))) for a in env.agents}


def rule_policies() -> dict[str, type]:
    """scenario -> its privileged rule policy class."""
    return {"highway": HighwayRule, "intersection": IntersectionRule, "merge": MergeRule, "highway-far": HighwayRule}


def policy_names() -> list[str]:
    """Every valid --method name of a reference policy."""
    return [f"constant:{a}" for a in ACTIONS] + ["random", "rule"]


def make_policy(name: str, scenario: str):
    """'constant:<ACTION>', 'random' or 'rule' -> a policy for `scenario`."""
    if name.startswith("constant:"):
        return ConstantPolicy(name.split(":", 1)[1])
    if name == "random":
        return RandomPolicy()
    if name == "rule":
        by_scenario = rule_policies()
        if scenario not in by_scenario:
            raise ValueError(f"no rule policy for scenario {scenario!r}; have: {sorted(by_scenario)}")
        return by_scenario[scenario]()
    raise ValueError(f"unknown reference policy {name!r}; valid: {policy_names()}")
