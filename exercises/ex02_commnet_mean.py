"""Exercise 2 (*): CommNet's message, the mean of the in-range messages.

Mirrors: baselines.py, `CommNet._communicate` (its `received` line) with the graph that
`CommNet.forward` builds; the project writes it with intnet.comm_range_graph and
intnet.masked_mean_messages. Paper: §IV-A baselines (CommNet, Sukhbaatar et al. 2016).

Agent i receives c_i = (1 / |S_i|) * sum_{j in S_i} h_j, where S_i holds the senders i hears:
every j != i that is within range of i (comm_mask[b, i, j]) with BOTH i and j active. An agent that
hears nobody (or is itself inactive) receives the zero vector. IC3Net's code divides by
(alive agents - 1) instead; that is the same only when everyone hears everyone.

Shapes: B episodes, N agents, D message size.
    messages   (B, N, D) float   h_j^{t-1}, the LSTM hidden states being broadcast
    comm_mask  (B, N, N) bool    env.comm_mask per episode; do not trust its diagonal
    active     (B, N)    bool
    returns    (B, N, D) float   c_i; differentiable in `messages`

Check: python -m exercises.check 2
"""

import torch
from torch import Tensor


def commnet_received(messages: Tensor, comm_mask: Tensor, active: Tensor) -> Tensor:
    """Mean of the messages each agent hears: (B, N, D), (B, N, N), (B, N) -> (B, N, D)."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    # The next lines build a 0/1 float graph adj[b, i, j] (range x active_i x active_j x not self),
    # then sum the messages with a batched matrix product and divide by the number of senders.
    raise NotImplementedError("exercise 2: fill in commnet_received in exercises/ex02_commnet_mean.py")
