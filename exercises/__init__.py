"""Coursework on the IntNet reference implementation: stubs to fill in and one checker.

Each `exNN_*.py` file is one exercise with a `YOUR CODE HERE` box; `python -m exercises.check N`
compares it with the project's own code (the answer lives in intnet.py, baselines.py, env.py and
train.py, never here). See exercises/README.md.
"""
