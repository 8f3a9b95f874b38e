"""The five meta-actions of highway-env's DiscreteMetaAction, by index: the one table that env.py's
agents act with and that policies.py, rules.py, train.py and evaluate.py name them by.

It sits below every other file (it imports nothing), so the reference policies (policies.py) and the
privileged rules (rules.py) both read it without importing each other, and train.py's --help stays light.
"""

ACTIONS = {"LANE_LEFT": 0, "IDLE": 1, "LANE_RIGHT": 2, "FASTER": 3, "SLOWER": 4}
"""action name -> index (env.py: 0 lane left, 1 idle, 2 lane right, 3 faster, 4 slower)."""
