"""Exercise 3 (**): Eq. (7), discounted returns and the masked actor-critic loss.

Mirrors: intnet.py, `discounted_returns` and `actor_critic_loss` (called by learner.compute_losses).
Paper: §III-C, Eq. (7); gamma = 0.9 and lambda = 0.01 in Table V.

Part A, the Monte-Carlo return, computed backwards in time:
    R_t = mask_t * (r_t + gamma * R_{t+1}),   R_T = 0
The mask is 1 while the episode runs and 0 after it, so a return never reaches past an episode's
end (a row may hold two episodes separated by a masked step). Which mask the trainer passes is its
choice: since env v2, learner.credited_returns passes the *episode's* running mask, so an agent's
return runs to the end of the episode, past its own arrival (the team keeps earning); v1 passed
the agent's own active mask and stopped the return at its arrival.

Part B, Eq. (7) with A = R - V:
    L = ( -sum A * log pi(a|o, m) * mask  +  lambda * sum (R - V)^2 * mask ) / n_env_steps
The advantage is a constant for the actor (V must not be trained by the policy term), the sums run
over every active agent-step, and the whole is divided by the number of env steps (b, t) in which
at least one agent is active (MAGIC/IC3Net normalise their gradients by steps, not by agents).
At least 1, so an all-masked batch gives 0, not NaN.

Shapes: B episodes, T time steps, N agents.
    rewards, mask, log_prob, value, returns   (B, T, N) float (mask may be bool)
    gamma, value_coeff                        float
    discounted_returns -> (B, T, N);  actor_critic_loss -> scalar tensor

Check: python -m exercises.check 3
"""

import torch
from torch import Tensor


def discounted_returns(rewards: Tensor, mask: Tensor, gamma: float) -> Tensor:
    """Part A: R_t = mask_t * (r_t + gamma * R_{t+1}); (B, T, N) -> (B, T, N)."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    # A loop over time (backwards) is fine here; every step handles all B x N entries at once.
    raise NotImplementedError("exercise 3: fill in discounted_returns in exercises/ex03_returns_a2c.py")


def actor_critic_loss(log_prob: Tensor, value: Tensor, returns: Tensor, mask: Tensor, value_coeff: float) -> Tensor:
    """Part B: Eq. (7), summed over active agent-steps, divided by the number of env steps -> scalar."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    raise NotImplementedError("exercise 3: fill in actor_critic_loss in exercises/ex03_returns_a2c.py")
