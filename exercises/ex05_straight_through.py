"""Exercise 5 (**): the scheduler's hard Gumbel-softmax with the straight-through gradient.

Mirrors: intnet.py, `straight_through_link`, called by `CommScheduler.forward` for every ordered
pair of agents. Paper: §III-B3 (the scheduler builds the 0/1 adjacency G^t); the mechanism is
MAGIC's sub-scheduler, F.gumbel_softmax(logits, hard=True).

For each pair (i, j) the scheduler's MLP gives 2 logits, channel 0 = "no link", channel 1 = "link".
With Gumbel(0, 1) noise g (given to you; the scheduler draws it):
    forward value:  G_ij = 1 if logits_1 + g_1 > logits_0 + g_0 else 0     (exactly 0 or 1; a tie is 0)
    backward:       dG_ij / dlogits = d soft_1 / dlogits,  soft = softmax((logits + g) / tau)
The forward value must be EXACTLY 0.0 or 1.0 (the graph is also a count of links, and a GAT weight):
add the soft gradient without touching the value. Not every way of writing the straight-through sum
does: `hard + soft - soft.detach()` gives 0.99999994 for some values, in float32.

Shapes: (...) any leading axes, e.g. (B, N, N).
    logits, noise  (..., 2) float
    temperature    float > 0 (tau; the project uses 1)
    returns        (...) float

Check: python -m exercises.check 5 (it also runs your function inside intnet.CommScheduler)
"""

import torch
from torch import Tensor


def straight_through_link(logits: Tensor, noise: Tensor, temperature: float = 1.0) -> Tensor:
    """(..., 2) logits and Gumbel noise -> (...) links, value 0/1, gradient of the soft sample's channel 1."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    raise NotImplementedError("exercise 5: fill in straight_through_link in exercises/ex05_straight_through.py")
