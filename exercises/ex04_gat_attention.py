"""Exercise 4 (**): Eq. (5), graph attention over a masked graph.

Mirrors: intnet.py, `gat_attention` (every GATLayer of IntNet, MAGIC and the scheduler's encoder runs
it). Paper: §III-B3, Eq. (5) and the weighted sum after it.

    e_ij     = LeakyReLU_0.2( a^T [W h_i || W h_j] )
    alpha_ij = adj_ij exp(e_ij) / sum_{k in N(i) u {i}} adj_ik exp(e_ik),   with adj_ii := 1
    h'_i     = sum_j alpha_ij W h_j                       (no activation here)

Agent i always attends to itself (the diagonal of adj is ignored and treated as 1), and to j only
where adj[i, j] = 1 (i RECEIVES from j). A row of alpha sums to one.

Part A (the paper): values of alpha and h', and their gradients with respect to h, W and a, on 0/1
graphs. Part B (the project's choice 13, docs/differences.md): the scheduler's graph is a
straight-through tensor, so alpha must be differentiable in adj. Write the masked softmax as
    numer_ij = adj_ij * exp(min(e_ij - shift_i, 0)),  shift_i = max_{k in N(i) u {i}} e_ik (detached),
    alpha_ij = numer_ij / sum_k numer_ik
instead of filling -inf into the closed links: it gives Eq. (5) exactly on 0/1 graphs, never
overflows, and d alpha / d adj is bounded even for a closed link that scores above every open one.

Shapes: N agents; leading axes (...) broadcast (GATLayer puts a head axis K there).
    h    (..., N, F_in)
    W    (..., F_in, F_out)
    a    (..., 2 * F_out)   first half multiplies W h_i (receiver), second half W h_j (sender)
    adj  (..., N, N)        float 0/1 (or straight-through)
    returns h_prime (..., N, F_out), alpha (..., N, N)

Check: python -m exercises.check 4
"""

import torch
import torch.nn.functional as F
from torch import Tensor


def gat_attention(h: Tensor, W: Tensor, a: Tensor, adj: Tensor):
    """Eq. (5): one attention head -> (h_prime (..., N, F_out), alpha (..., N, N))."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    # Hint: a^T [W h_i || W h_j] = a[:F_out] . W h_i + a[F_out:] . W h_j, so compute one score per
    # node and broadcast (..., N, 1) + (..., 1, N) instead of building every concatenated pair.
    raise NotImplementedError("exercise 4: fill in gat_attention in exercises/ex04_gat_attention.py")
