"""Exercise 1 (*): the 60 m communication mask from positions.

Mirrors: env.py, `_MultiAgentDriving.comm_mask` (what `CAVParallelEnv.comm_mask` holds after every
reset and step). Paper: §III-D, "limit agent communication to 60 meters to align with DSRC".

Two CAVs i != j may exchange messages when both are still on the road (active) and their centres
are at most `comm_range` metres apart (the boundary counts: 60.0 m apart is in range). A CAV never
sends to itself, so the diagonal is False. The mask is symmetric: range is a physical distance.

Shapes: N agents.
    positions   (N, 2) float   world x, y of every CAV [m]
    active      (N,)   bool    the CAV is still driving (not arrived, not crashed out)
    comm_range  float          [m], env.COMM_RANGE = 60.0
    returns     (N, N) bool    mask[i, j] = True when i and j can talk

Check: python -m exercises.check 1
"""

import numpy as np


def comm_range_mask(positions: np.ndarray, active: np.ndarray, comm_range: float = 60.0) -> np.ndarray:
    """(N, 2) positions, (N,) active, range [m] -> (N, N) bool mask, diagonal False."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    # The next lines compute all pairwise distances at once (broadcast (N,1,2) against (1,N,2)),
    # then combine "in range", "both active" and "not myself". No Python loop over agents.
    raise NotImplementedError("exercise 1: fill in comm_range_mask in exercises/ex01_comm_mask.py")
