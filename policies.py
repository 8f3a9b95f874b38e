"""Reference policies for the scenarios of env.py: the floors and ceilings of every table.

A learned policy only means something next to policies that ignore their inputs (floors) and a
policy that reads the simulator's state (a ceiling). This file holds them, read like the rest:

  ConstantPolicy   always the same meta-action ("constant:SLOWER", ...)      floor
  RandomPolicy     uniform over the 5 meta-actions ("random")                floor
  rule policies    privileged, rule-based, one per scenario ("rule"), in     ceiling
                   rules.py; they read `env.core` (the highway-env env: every vehicle's position, speed,
                   lane, route), which no learned agent sees; a student compares a learned
                   policy with them.

Every policy has the same two methods, so evaluate.py plays them exactly like a trained model:
    policy.reset(env, seed)   once per episode, after env.reset (seeds its own randomness)
    policy.act(env) -> {agent: action} for every agent in env.agents

Actions are highway-env's DiscreteMetaAction indices (env.py): 0 LANE_LEFT, 1 IDLE,
2 LANE_RIGHT, 3 FASTER, 4 SLOWER.
"""

from __future__ import annotations

import numpy as np

from actions import ACTIONS
ACTION_NAMES = {v: k for k, v in ACTIONS.items()}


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
    """scenario -> its privileged rule policy class (rules.py, imported on first use: it pulls in highway-env)."""
    import rules

    return {"highway": rules.HighwayRule, "intersection": rules.IntersectionRule, "merge": rules.MergeRule,
            "highway-far": rules.HighwayRule}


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
        rules = rule_policies()
        if scenario not in rules:
            raise ValueError(f"no rule policy for scenario {scenario!r}; have: {sorted(rules)}")
        return rules[scenario]()
    raise ValueError(f"unknown reference policy {name!r}; valid: {policy_names()}")
