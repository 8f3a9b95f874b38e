"""Exercise 6 (***): Eq. (1) the policy fingerprint, Eqs. (2)-(4) the recursive intention forecast.

Mirrors: intnet.py, `IntNet.initial_state` (fp^{-1}), `StepOutput.probs` (fp^t) and
`IntNet.predict_intentions` (with `ObservationPredictor` = f_obs); choices 2, 4-9 of docs/differences.md
("The model's choices"). Paper: §III-B1 Eq. (1), §III-B2 Eqs. (2)-(4).

You get a built IntNet `model` and use its pieces (do not call model.predict_intentions):
    model.obs_predictor(obs, own_fp, others_fp)   f_obs: (B,N,O), (B,N,A), (B,N,A) -> (B,N,O)
    model.encoder(obs, h, c)                      f_enc: one LSTM step -> (h, c), the message is h
    model._round1(messages, fingerprints, graph)  first communication round (GAT on [m_i, fp_i])
    model._round2(round1_out, intentions, graph, active)   second round; intentions (B, N, H_cfg, A)
    model.heads.policy(features)                  policy logits from cat([h, comm], -1)
    intnet.masked_mean_messages(x, graph)         mean of what each agent received over `graph`
    model.cfg.horizon (H_cfg), model.n_actions (A)

Part A, Eq. (1):
    initial_fingerprint: at t = 0 no decision was made yet, so fp^{-1} is uniform over the A actions.
    policy_fingerprint:  fp_i^t = pi(. | o_i^t, m_-i^t), the action distribution of the policy head
                         on cat([h, comm], -1) (probabilities, not logits).

Part B, Eqs. (2)-(4), for every agent at once, h = 1 .. horizon:
    others      = mean of the fingerprints i received over graph1              (fp_-i, zero if nobody)
    o_hat       = f_obs(o_hat, fp, others), DETACHED  (o_hat starts at o^t, fp at fp^{t-1})
    h, c        = f_enc(o_hat, h, c)                   (an imagined step; never written back)
    comm        = _round2(_round1(h, fp, graph1), ZEROS of shape (B, N, H_cfg, A), graph2, active)
    fp          = policy_fingerprint(model, h, comm)   (Eq. 3) -> this is fp^{t+h}
    return I = [fp^{t+H}, ..., fp^{t+1}] stacked on a new axis -2   (Eq. 2 order: latest first)
Why detached: f_obs is trained by Eq. (6) alone (choice 9); the actor-critic loss still trains the
encoder, the GATs and the heads through the imagined steps. `horizon` may be smaller than H_cfg.

Shapes: B episodes, N agents, O observation size, D = enc_hid_size, A actions, H horizon.
    obs (B, N, O); h, c (B, N, D); fingerprint (B, N, A) = fp^{t-1}; graph1, graph2 (B, N, N) 0/1;
    active (B, N) bool -> intentions (B, N, H, A)

Check: python -m exercises.check 6
"""

import torch
from torch import Tensor

import intnet  # noqa: F401  (intnet.masked_mean_messages)


def initial_fingerprint(batch_size: int, n_agents: int, n_actions: int) -> Tensor:
    """Eq. (1) at t = 0: fp^{-1}, (B, N, A)."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    raise NotImplementedError("exercise 6: fill in initial_fingerprint in exercises/ex06_intentions.py")


def policy_fingerprint(model, h: Tensor, comm: Tensor) -> Tensor:
    """Eq. (1): fp^t from the head input cat(h, comm): (B, N, D), (B, N, D) -> (B, N, A)."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    raise NotImplementedError("exercise 6: fill in policy_fingerprint in exercises/ex06_intentions.py")


def predict_intentions(model, obs: Tensor, h: Tensor, c: Tensor, fingerprint: Tensor, graph1: Tensor,
                       graph2: Tensor, active: Tensor, horizon: int) -> Tensor:
    """Eqs. (2)-(4): the intention set I_i^{t+H} of every agent -> (B, N, horizon, A), fp^{t+H} first."""
    #######################
    #                     #
    #   YOUR CODE HERE    #
    #                     #
    #######################
    # One pass of a loop over h = 1..horizon handles every agent of every episode (no loop over agents).
    raise NotImplementedError("exercise 6: fill in predict_intentions in exercises/ex06_intentions.py")
