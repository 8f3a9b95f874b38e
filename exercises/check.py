"""The checker of the coursework: `python -m exercises.check N` compares exercise N with the project.

The answer is the project's own code (env.py, intnet.py, baselines.py), called here through small
adapters (a fake road for env's comm_mask, a tiny IntNet for the intention forecast, a one-obstacle
scene for the LiDAR): no second copy of it lives in exercises/. Each check feeds the student's
function and the project's the same hand-made and random inputs and compares values, shapes, masks
and, where training depends on them, gradients; it stops at the first difference and prints it with
a hint.

    python -m exercises.check            list the exercises
    python -m exercises.check 1          check exercises/ex01_comm_mask.py
    python -m exercises.check 1 --solution   run the same check on the project's code (must pass)
    python -m exercises.check all        every implementation exercise
    python -m exercises.check 8 [--runs runs/A runs/B ...]   an experiment: the command, the measured
                                         ranges, and a summary of your runs against them

Exit code 0 when every checked exercise passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import math
import os
import sys
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Callable

import numpy as np

# the project's modules (env, intnet, ...) sit in the repository root, one level above this folder
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


class Mismatch(Exception):
    """The first difference between the student's answer and the project's: what differs, and a hint."""

    def __init__(self, what: str, hint: str = ""):
        super().__init__(what)
        self.what, self.hint = what, hint


@dataclass
class Result:
    passed: bool
    text: str


# ----------------------------------------------------------------------------------------------
# Comparison helpers: one place that turns "arrays differ" into a readable first difference
# ----------------------------------------------------------------------------------------------
def _np(x):
    """A tensor, array or number as a numpy array (detached, on the CPU)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _fmt(x) -> str:
    a = np.asarray(x)
    if a.dtype == bool or a.ndim == 0:
        return repr(a.item()) if a.ndim == 0 else np.array2string(a)
    return np.array2string(a, precision=5, suppress_small=True, max_line_width=100, threshold=20)


def expect_close(case: str, name: str, got, want, hint: str = "", atol: float = 1e-5, rtol: float = 1e-5,
                 exact: bool = False) -> None:
    """Raise Mismatch on the first of: not an array, wrong shape, NaN/inf where the project has none,
    wrong bool-ness, a value further than atol + rtol*|want| (or any difference when exact)."""
    if got is None:
        raise Mismatch(f"case '{case}': {name} is None, expected an array of shape {tuple(_np(want).shape)}",
                       "did you forget a `return`?")
    g, w = _np(got), _np(want)
    if g.shape != w.shape:
        raise Mismatch(f"case '{case}': {name} has shape {tuple(g.shape)}, expected {tuple(w.shape)}", hint)
    if w.dtype == bool:
        if g.dtype != bool:
            raise Mismatch(f"case '{case}': {name} has dtype {g.dtype}, expected bool",
                           "compare with <=, combine with & (not +, not *): the result is a bool array")
        wrong = np.argwhere(g != w)
    else:
        g, w = g.astype(np.float64), w.astype(np.float64)
        if not np.all(np.isfinite(g) | ~np.isfinite(w)):
            index = tuple(int(i) for i in np.argwhere(~np.isfinite(g) & np.isfinite(w))[0])
            raise Mismatch(f"case '{case}': {name}{list(index)} = {g[index]}, expected {w[index]:.6g}",
                           hint or "a NaN/inf: a 0/0, an exp that overflowed, or -inf times 0?")
        tol = 0.0 if exact else atol + rtol * np.abs(w)
        wrong = np.argwhere(~(np.abs(g - w) <= tol) & ~(np.isinf(w) & (g == w)))
    if len(wrong):
        index = tuple(int(i) for i in wrong[0])
        at = list(index) if index else ""
        more = f" ({len(wrong)} entries differ)" if len(wrong) > 1 else ""
        gv, wv = g[index] if index else g, w[index] if index else w
        extra = f" (difference {float(gv) - float(wv):.3g})" if exact and w.dtype != bool else ""
        raise Mismatch(f"case '{case}': {name}{at} = {_fmt(gv)}, expected {_fmt(wv)}{extra}{more}", hint)


def _call(case: str, fn: Callable, *args, **kwargs):
    """Call the student's function; a crash is a mismatch too, with the case that caused it."""
    try:
        return fn(*args, **kwargs)
    except NotImplementedError:
        raise
    except Exception as error:  # the student's bug, reported with the case that caused it
        raise Mismatch(f"case '{case}': {getattr(fn, '__name__', 'your function')} raised "
                       f"{type(error).__name__}: {error}",
                       "run the case by hand in a Python shell; the inputs are described in the case name") from error


def _torch():
    import torch

    torch.set_num_threads(1)  # tiny tensors: threads only add overhead on a busy machine
    return torch


# ----------------------------------------------------------------------------------------------
# Exercise 1: the 60 m communication mask (env._MultiAgentDriving.comm_mask)
# ----------------------------------------------------------------------------------------------
def _solution_comm_mask():
    import env

    def comm_range_mask(positions, active, comm_range=env.COMM_RANGE):
        # env's method reads only controlled_vehicles[*].position and active: give it a fake road
        road = SimpleNamespace(controlled_vehicles=[SimpleNamespace(position=np.asarray(p, float)) for p in positions],
                               active=np.asarray(active, bool))
        return env._MultiAgentDriving.comm_mask(road, comm_range)

    return SimpleNamespace(comm_range_mask=comm_range_mask)


def _check_comm_mask(answer, reference) -> int:
    rng = np.random.default_rng(1)
    cases = [
        ("two CAVs exactly 60 m apart (the boundary is in range)", [[0, 0], [60, 0]], [True, True], 60.0),
        ("two CAVs 60.01 m apart", [[0, 0], [0, 60.01]], [True, True], 60.0),
        ("three CAVs, the middle one inactive", [[0, 0], [10, 0], [20, 0]], [True, False, True], 60.0),
        ("diagonal 3-4-5 triangle, 50 m", [[0, 0], [30, 40], [100, 0]], [True, True, True], 60.0),
        ("one CAV alone", [[5, 5]], [True], 60.0),
        ("a shorter range of 25 m", [[0, 0], [20, 0], [45, 0]], [True, True, True], 25.0),
    ]
    for n in (4, 8, 10):
        for _ in range(3):
            cases.append((f"random {n} CAVs within 150 m", rng.uniform(0, 150, (n, 2)), rng.random(n) < 0.8, 60.0))
    for case, positions, active, comm_range in cases:
        positions, active = np.asarray(positions, float), np.asarray(active, bool)
        got = _call(case, answer.comm_range_mask, positions, active, comm_range)
        want = reference.comm_range_mask(positions, active, comm_range)
        expect_close(case, "comm_range_mask(...)", got, want, _comm_mask_hint(got, want, positions, active, comm_range))
    return len(cases)


def _comm_mask_hint(got, want, positions, active, comm_range) -> str:
    """The hint for the property that the first wrong entry (i, j) tests: the diagonal, an inactive end,
    the boundary distance, or the distance itself (each case can fail on any of them)."""
    g, w = _np(got), _np(want)
    if g.shape != w.shape:
        return "one row and one column per CAV: an (N, N) bool array"
    wrong = np.argwhere(g != w)
    if not len(wrong):
        return ""
    i, j = (int(k) for k in wrong[0])
    distance = float(np.linalg.norm(positions[i] - positions[j]))
    if i == j:
        return "a CAV never talks to itself: the diagonal is False"
    if not (active[i] and active[j]):
        return "both ends must be active: mask & active[:, None] & active[None, :]"
    if abs(distance - comm_range) < 1e-9:
        return "the boundary counts: in range means distance <= comm_range (not <)"
    return (f"CAVs {i} and {j} are {distance:.2f} m apart (range {comm_range:g} m): distance = norm(p_i - p_j) in "
            f"metres, True when <= comm_range, both active, i != j")


# ----------------------------------------------------------------------------------------------
# Exercise 2: CommNet's mean of in-range messages (baselines.CommNet)
# ----------------------------------------------------------------------------------------------
def _solution_commnet():
    import intnet

    def commnet_received(messages, comm_mask, active):
        # exactly the `received` of CommNet._communicate on the graph CommNet.forward builds
        return intnet.masked_mean_messages(messages, intnet.comm_range_graph(comm_mask, active))

    return SimpleNamespace(commnet_received=commnet_received)


def _check_commnet(answer, reference) -> int:
    torch = _torch()
    gen = torch.Generator().manual_seed(2)
    eye = torch.eye(3, dtype=torch.bool)
    cases = [
        ("3 agents all in range, diagonal of comm_mask set True", torch.ones(1, 3, 3, dtype=torch.bool),
         torch.ones(1, 3, dtype=torch.bool),
         "no self-message: remove the diagonal yourself (CommNet's c_i averages the OTHER agents)"),
        ("agent 2 out of everyone's range (receives zero)", torch.tensor([[[0, 1, 0], [1, 0, 0], [0, 0, 0]]]).bool(),
         torch.ones(1, 3, dtype=torch.bool),
         "an agent that hears nobody receives the zero vector (clamp the count at 1, do not divide by 0)"),
        ("agent 1 inactive: it neither sends nor receives", ~eye[None], torch.tensor([[True, False, True]]),
         "an inactive agent neither sends nor receives: multiply by active_i and active_j"),
    ]
    for b, n in ((2, 4), (3, 6), (1, 10)):
        mask = torch.rand(b, n, n, generator=gen) < 0.6
        cases.append((f"random B={b}, N={n}", mask | mask.transpose(1, 2), torch.rand(b, n, generator=gen) < 0.8,
                      "c_i = sum_j adj_ij h_j / sum_j adj_ij with adj = range x active_i x active_j x (i != j)"))
    for case, mask, active, hint in cases:
        b, n = active.shape
        messages = torch.randn(b, n, 5, generator=gen)
        mine, theirs = messages.clone().requires_grad_(), messages.clone().requires_grad_()
        got = _call(case, answer.commnet_received, mine, mask.clone(), active.clone())
        want = reference.commnet_received(theirs, mask, active)
        expect_close(case, "commnet_received(...)", got, want, hint)
        weights = torch.randn(want.shape, generator=gen)
        if not getattr(got, "requires_grad", False):
            raise Mismatch(f"case '{case}': the result carries no gradient to `messages`",
                           "use torch operations on `messages` (no .numpy(), no .detach()): CommNet learns through it")
        (got * weights).sum().backward()
        (want * weights).sum().backward()
        expect_close(case, "d(sum w * result)/d messages", mine.grad, theirs.grad, hint)
    return len(cases)


# ----------------------------------------------------------------------------------------------
# Exercise 3: Eq. (7), discounted returns and the masked A2C loss (intnet.py)
# ----------------------------------------------------------------------------------------------
def _solution_returns_a2c():
    import intnet

    return SimpleNamespace(discounted_returns=intnet.discounted_returns, actor_critic_loss=intnet.actor_critic_loss)


def _check_returns_a2c(answer, reference) -> int:
    torch = _torch()
    gen = torch.Generator().manual_seed(3)
    count = 0
    # Part A: returns
    one = torch.tensor([[[1.0], [1.0], [1.0]]])                     # (1, 3, 1)
    return_cases = [
        ("one agent, rewards 1, 1, 1, gamma 0.5 (R = 1.75, 1.5, 1)", one, torch.ones(1, 3, 1), 0.5,
         "R_t = r_t + gamma * R_{t+1}, computed from the LAST step backwards"),
        ("two episodes in one row, separated by a masked step", torch.tensor([[[1.0], [2.0], [5.0], [3.0]]]),
         torch.tensor([[[1.0], [1.0], [0.0], [1.0]]]), 0.9,
         "R_t is 0 where mask is 0, and the running return restarts there: R_t = mask_t * (r_t + gamma R_{t+1})"),
        ("agent 1 ends at t = 1 (its own mask), agent 0 runs on; gamma 1", torch.ones(1, 4, 2),
         torch.tensor([[[1.0, 1.0], [1.0, 1.0], [1.0, 0.0], [1.0, 0.0]]]), 1.0,
         "each agent (last axis) has its own return; the mask stops agent 1's at its end"),
        ("bool mask", torch.ones(1, 3, 1), torch.tensor([[[True], [True], [False]]]), 0.9,
         "accept a bool mask: convert it with mask.to(rewards.dtype)"),
    ]
    for b, t, n in ((2, 7, 3), (4, 40, 4)):
        mask = (torch.rand(b, t, n, generator=gen) < 0.85).float()
        return_cases.append((f"random B={b}, T={t}, N={n}, gamma 0.9", torch.randn(b, t, n, generator=gen), mask, 0.9,
                             "R_t = mask_t * (r_t + gamma * R_{t+1}) for every b, n at once"))
    for case, rewards, mask, gamma, hint in return_cases:
        got = _call(case, answer.discounted_returns, rewards.clone(), mask.clone(), gamma)
        expect_close(case, "discounted_returns(...)", got, reference.discounted_returns(rewards, mask, gamma), hint)
        count += 1
    # Part B: the loss, its value and its gradients (V detached in the advantage, the step normaliser)
    loss_cases = [
        ("one agent-step: log_prob -1, V 0.5, R 2, lambda 0.01", (1, 1, 1), torch.ones(1, 1, 1), 0.01,
         "L = (-(R - V) * log_prob + lambda * (R - V)^2) / n_env_steps for one step"),
        # one env step, so this case tests the mask alone (the step normaliser is the next case's property)
        ("2 agents in one env step, agent 1 masked: only active agent-steps count", (1, 1, 2),
         torch.tensor([[[1.0, 0.0]]]), 0.01, "multiply both terms by the mask before summing"),
        ("3 env steps, 2 agents each: divide by env steps (3), not agent-steps (6)", (1, 3, 2), torch.ones(1, 3, 2),
         0.5, "divide by the number of (b, t) with any active agent: (mask.sum(-1) > 0).sum()"),
        ("a batch with every step masked: loss 0, not NaN", (1, 2, 2), torch.zeros(1, 2, 2), 0.01,
         "clamp the number of env steps at 1"),
    ]
    for b, t, n in ((2, 6, 3), (3, 40, 4)):
        loss_cases.append((f"random B={b}, T={t}, N={n}", (b, t, n), (torch.rand(b, t, n, generator=gen) < 0.8).float(),
                           0.01, "Eq. (7): sum over active agent-steps, divided by the number of env steps"))
    for case, shape, mask, value_coeff, hint in loss_cases:
        if case.startswith("one agent-step"):
            log_prob, value, returns = -torch.ones(shape), torch.full(shape, 0.5), torch.full(shape, 2.0)
        else:
            log_prob = -torch.rand(shape, generator=gen) * 2
            value, returns = torch.randn(shape, generator=gen), torch.randn(shape, generator=gen)
        leaves_mine = [log_prob.clone().requires_grad_(), value.clone().requires_grad_()]
        leaves_ref = [log_prob.clone().requires_grad_(), value.clone().requires_grad_()]
        got = _call(case, answer.actor_critic_loss, *leaves_mine, returns.clone(), mask.clone(), value_coeff)
        want = reference.actor_critic_loss(*leaves_ref, returns, mask, value_coeff)
        expect_close(case, "actor_critic_loss(...)", got, want, hint)
        if not getattr(got, "requires_grad", False):
            raise Mismatch(f"case '{case}': the loss carries no gradient", "build it from log_prob and value with torch ops")
        got.backward()
        want.backward()
        for name, mine, ref, grad_hint in (
                ("d loss / d log_prob", leaves_mine[0], leaves_ref[0], "the actor's gradient is -A * mask / n_env_steps"),
                ("d loss / d value", leaves_mine[1], leaves_ref[1],
                 "the value is trained by the critic term only: detach the advantage, A = (R - V).detach()")):
            grad = mine.grad if mine.grad is not None else torch.zeros_like(mine)
            expect_close(case, name, grad, ref.grad, grad_hint)
        count += 1
    return count


# ----------------------------------------------------------------------------------------------
# Exercise 4: Eq. (5) attention over a masked graph (intnet.gat_attention)
# ----------------------------------------------------------------------------------------------
def _solution_gat():
    import intnet

    return SimpleNamespace(gat_attention=intnet.gat_attention)


def _check_gat(answer, reference) -> int:
    torch = _torch()
    gen = torch.Generator().manual_seed(4)
    n = 4
    full, empty = 1.0 - torch.eye(n), torch.zeros(n, n)
    chain = torch.tensor([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]], dtype=torch.float32)
    directed = torch.tensor([[0, 1, 1, 1], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]], dtype=torch.float32)
    diag_ones = chain.clone().fill_diagonal_(1.0)  # the chain again, its diagonal written as 1
    cases = [  # (case, h shape, W shape, a shape, adj, hint)
        ("empty graph: every agent attends only to itself", (n, 3), (3, 2), (4,), empty,
         "i is always in its own neighbourhood (N(i) u {i}); with no neighbour alpha is the identity"),
        ("complete graph, no diagonal given", (n, 3), (3, 2), (4,), full,
         "e_ij = LeakyReLU_0.2(a[:F_out] . W h_i + a[F_out:] . W h_j): receiver first, sender second"),
        ("chain graph 0-1-2-3", (n, 3), (3, 2), (4,), chain,
         "softmax over the neighbourhood only: closed links get alpha = 0"),
        ("chain graph with adj's diagonal = 1 (must equal the previous case)", (n, 3), (3, 2), (4,), diag_ones,
         "the diagonal of adj is ignored: i is always included once"),
        ("directed star: 0 receives from everyone, nobody receives from 0", (n, 3), (3, 2), (4,), directed,
         "adj[i, j] = 1 means i RECEIVES from j: row i is i's neighbourhood"),
        ("a batch of 2 graphs, a head axis K = 3 (as GATLayer calls it)", (2, 1, 5, 6), (3, 6, 4), (3, 8),
         (torch.rand(2, 1, 5, 5, generator=gen) < 0.5).float(),
         "leading axes broadcast: use h @ W and index a[..., :F_out], a[..., F_out:]"),
        ("large scores (a x 30): no overflow", (n, 3), (3, 2), (4,), chain,
         "subtract the neighbourhood's maximum score before exp"),
    ]
    for k in range(3):
        cases.append((f"random graph {k}, B=3, N=6", (3, 6, 5), (5, 4), (8,),
                      (torch.rand(3, 6, 6, generator=gen) < 0.5).float(),
                      "Eq. (5): masked softmax of e over N(i) u {i}, then h'_i = sum_j alpha_ij W h_j"))
    count = 0
    for case, h_shape, w_shape, a_shape, adj, hint in cases:
        h, W = torch.randn(h_shape, generator=gen), torch.randn(w_shape, generator=gen)
        a = torch.randn(a_shape, generator=gen) * (30.0 if "large" in case else 1.0)
        mine = [x.clone().requires_grad_() for x in (h, W, a)]
        ref = [x.clone().requires_grad_() for x in (h, W, a)]
        got = _call(case, answer.gat_attention, *mine, adj.clone())
        want = reference.gat_attention(*ref, adj)
        if not (isinstance(got, tuple) and len(got) == 2):
            raise Mismatch(f"case '{case}': gat_attention returned {type(got).__name__}, expected a tuple (h_prime, alpha)")
        expect_close(case, "alpha", got[1], want[1], hint)
        expect_close(case, "h_prime", got[0], want[0], "h'_i = sum_j alpha_ij W h_j, no activation")
        weights = torch.randn(want[0].shape, generator=gen)
        (got[0] * weights).sum().backward()
        (want[0] * weights).sum().backward()
        for name, m, r in zip(("d/dh", "d/dW", "d/da"), mine, ref):
            grad = m.grad if m.grad is not None else torch.zeros_like(m)
            expect_close(case, f"{name} of sum(w * h_prime)", grad, r.grad,
                         "values match but gradients do not: no .detach() on the scores or on W h")
        count += 1
    # Part B: the straight-through graph needs d alpha / d adj (the scheduler learns through it)
    for case, adj, scale in (
            ("part B: d alpha / d adj on random 0/1 graphs", (torch.rand(2, 5, 5, generator=gen) < 0.5).float(), 1.0),
            # sparse graphs and large scores: some closed link scores above every open one of its row
            ("part B: d alpha / d adj, closed links scoring above every open one",
             (torch.rand(20, 5, 5, generator=gen) < 0.25).float(), 4.0)):
        h, W = torch.randn(adj.shape[0], 5, 3, generator=gen), torch.randn(3, 2, generator=gen)
        a = torch.randn(4, generator=gen) * scale
        adj_mine, adj_ref = adj.clone().requires_grad_(), adj.clone().requires_grad_()
        got = _call(case, answer.gat_attention, h, W, a, adj_mine)
        want = reference.gat_attention(h, W, a, adj_ref)
        weights = torch.randn(want[1].shape, generator=gen)
        try:
            (got[1] * weights).sum().backward()
        except RuntimeError:
            pass  # no graph to adj at all: reported just below
        (want[1] * weights).sum().backward()
        grad = adj_mine.grad if adj_mine.grad is not None else torch.zeros_like(adj_mine)
        expect_close(case, "d(sum w * alpha)/d adj", grad, adj_ref.grad,
                     "part B: write alpha_ij = adj_ij * exp(min(e_ij - shift_i, 0)) / sum_k (...), shift_i the "
                     "detached max over N(i) u {i}, instead of masked_fill(-inf): see the stub's docstring")
        count += 1
    return count


# ----------------------------------------------------------------------------------------------
# Exercise 5: hard Gumbel-softmax, straight-through (intnet.straight_through_link, CommScheduler)
# ----------------------------------------------------------------------------------------------
def _solution_straight_through():
    import intnet

    return SimpleNamespace(straight_through_link=intnet.straight_through_link)


def _check_straight_through(answer, reference) -> int:
    torch = _torch()
    from unittest import mock

    import intnet

    gen = torch.Generator().manual_seed(5)
    cases = [
        ("a tie (logits + noise equal): no link", torch.zeros(1, 2), torch.zeros(1, 2), 1.0,
         "channel 1 must be strictly larger to open the link (a tie is 0)"),
        ("channel 1 clearly ahead: link", torch.tensor([[0.0, 3.0]]), torch.zeros(1, 2), 1.0,
         "the value is 1.0 where logits_1 + noise_1 > logits_0 + noise_0"),
        ("the noise decides against the logits", torch.tensor([[0.0, 1.0]]), torch.tensor([[2.0, 0.0]]), 1.0,
         "compare the PERTURBED logits, logits + noise"),
    ]
    for shape, tau in (((6, 6, 2), 1.0), ((3, 5, 5, 2), 0.5), ((400, 2), 2.0), ((4000, 2), 1.0)):
        noise = -torch.empty(shape).exponential_(generator=gen).log()
        cases.append((f"random {tuple(shape)}, tau {tau}", torch.randn(shape, generator=gen) * 2, noise, tau,
                      "the gradient is that of softmax((logits + noise) / tau)[..., 1]"))
    for case, logits, noise, tau, hint in cases:
        mine, ref = logits.clone().requires_grad_(), logits.clone().requires_grad_()
        got = _call(case, answer.straight_through_link, mine, noise.clone(), tau)
        want = reference.straight_through_link(ref, noise, tau)
        expect_close(case, "link value", got, want, hint)
        expect_close(case, "link value (exactly)", got, want, "the value must be EXACTLY 0.0 or 1.0: `hard + "
                     "soft - soft.detach()` rounds to 0.99999994 for some soft values; add to `hard` a term that is "
                     "exactly 0 in value but carries the soft gradient", exact=True)
        if not getattr(got, "requires_grad", False):
            raise Mismatch(f"case '{case}': the link carries no gradient to the logits",
                           "a hard threshold alone has no gradient: add the soft sample's gradient (straight-through)")
        weights = torch.randn(want.shape, generator=gen)
        (got * weights).sum().backward()
        (want * weights).sum().backward()
        grad = mine.grad if mine.grad is not None else torch.zeros_like(mine)
        expect_close(case, "d(sum w * link)/d logits", grad, ref.grad,
                     "the gradient is that of soft = softmax((logits + noise) / tau)[..., 1], temperature included")
    # the same function inside the project's scheduler: graphs and gradients of its parameters
    case = "inside intnet.CommScheduler (2 graphs, B=2, N=5, fixed Gumbel draws)"
    torch.manual_seed(5)
    scheduler = intnet.CommScheduler(hid_size=8, encoder_out_size=4, encoder_num_heads=2, n_graphs=2)
    messages = torch.randn(2, 5, 8, generator=gen)
    allowed = intnet.comm_range_graph(torch.rand(2, 5, 5, generator=gen) < 0.7, torch.ones(2, 5, dtype=torch.bool))
    draws = {f"gumbel_{k}": -torch.empty(2, 5, 5, 2).exponential_(generator=gen).log() for k in (1, 2)}
    weights = torch.randn(2, 5, 5, generator=gen)

    def run(link_fn):
        scheduler.zero_grad()
        with mock.patch.object(intnet, "straight_through_link", link_fn):
            graphs, _ = scheduler(messages, allowed, draws)
        sum(((g * weights).sum() for g in graphs)).backward()
        return graphs, {name: p.grad.clone() for name, p in scheduler.named_parameters() if p.grad is not None}

    try:
        got_graphs, got_grads = run(answer.straight_through_link)
    except NotImplementedError:
        raise
    except Exception as error:
        raise Mismatch(f"case '{case}': {type(error).__name__}: {error}", "the scheduler calls it with (B, N, N, 2) tensors")
    want_graphs, want_grads = run(reference.straight_through_link)
    for k, (g, w) in enumerate(zip(got_graphs, want_graphs), start=1):
        expect_close(case, f"graph {k}", g, w, "the scheduler's graph is your link times the allowed graph", exact=True)
    for name, grad in want_grads.items():
        expect_close(case, f"gradient of scheduler.{name}", got_grads.get(name, torch.zeros_like(grad)), grad,
                     "the scheduler learns only through the soft gradient of your link")
    return len(cases) + 1


# ----------------------------------------------------------------------------------------------
# Exercise 6: Eq. (1) fingerprint and Eq. (4) recursive intention forecast (intnet.IntNet)
# ----------------------------------------------------------------------------------------------
def _solution_intentions():
    def initial_fingerprint(batch_size, n_agents, n_actions):
        import intnet  # an IntNet's initial state holds fp^{-1}; the model's sizes do not matter here

        cfg = intnet.IntNetConfig(enc_hid_size=2, gat_hid_size=1, gat_num_heads=1, gat_encoder_out_size=2,
                                  obs_predictor_hid_size=2, use_scheduler=False)
        return intnet.IntNet(1, n_actions, cfg).initial_state(batch_size, n_agents)["fingerprint"]

    def policy_fingerprint(model, h, comm):
        return _forward_fingerprint(model, h, comm)

    def predict_intentions(model, obs, h, c, fingerprint, graph1, graph2, active, horizon):
        return model.predict_intentions(obs, h, c, fingerprint, graph1, graph2, active, horizon)

    return SimpleNamespace(initial_fingerprint=initial_fingerprint, policy_fingerprint=policy_fingerprint,
                           predict_intentions=predict_intentions)


def _forward_fingerprint(model, h, comm):
    """fp^t for the head input cat(h, comm): the heads and sampling helper IntNet.forward runs (out.probs)."""
    torch = _torch()
    import intnet

    logits, _ = model.heads(torch.cat([h, comm], dim=-1))
    return intnet.sample_categorical(logits, greedy=True)[3]


def _tiny_intnet(horizon: int, seed: int):
    torch = _torch()
    import intnet

    torch.manual_seed(seed)
    cfg = intnet.IntNetConfig(enc_hid_size=8, gat_hid_size=4, gat_num_heads=2, gat_encoder_out_size=4,
                              gat_encoder_num_heads=2, obs_predictor_hid_size=8, horizon=horizon)
    model = intnet.IntNet(obs_dim=6, n_actions=5, cfg=cfg)
    # f_obs starts as "no change" (its last layer is zero): give it weights, so that feeding the real
    # observation where the predicted one belongs cannot go unnoticed
    torch.nn.init.normal_(model.obs_predictor.net[-1].weight, std=0.3)
    torch.nn.init.normal_(model.obs_predictor.net[-1].bias, std=0.3)
    return model


def _check_intentions(answer, reference) -> int:
    torch = _torch()
    import intnet

    gen = torch.Generator().manual_seed(6)
    count = 0
    # Eq. (1) at t = 0
    for b, n, a in ((1, 1, 5), (2, 4, 5), (3, 2, 3)):
        case = f"fp^(-1) for B={b}, N={n}, A={a}"
        got = _call(case, answer.initial_fingerprint, b, n, a)
        expect_close(case, "initial_fingerprint(...)", got, reference.initial_fingerprint(b, n, a),
                     "at t = 0 there is no previous decision: the uniform distribution over the A actions (choice 2)")
        count += 1
    # Eq. (1): fp^t is the policy's action distribution; compared with what IntNet.forward returns as out.probs
    model = _tiny_intnet(2, 60)
    obs, active = torch.randn(2, 4, 6, generator=gen), torch.ones(2, 4, dtype=torch.bool)
    seen = []  # the heads' input cat(h, comm) of the real step (the first call; imagined steps call heads.policy)
    hook = model.heads.register_forward_hook(lambda module, inputs, output: seen.append(inputs[0]) and None)
    with torch.no_grad():
        out, _ = model(obs, model.initial_state(2, 4), torch.ones(2, 4, 4, dtype=torch.bool), active, greedy=True)
    hook.remove()
    h, comm = seen[0].split(model.cfg.enc_hid_size, dim=-1)
    case = "fp^t of one IntNet.forward step (B=2, N=4)"
    got = _call(case, answer.policy_fingerprint, model, h, comm)
    expect_close(case, "policy_fingerprint(model, h, comm)", got, out.probs,
                 "fp^t = softmax(model.heads.policy(cat([h, comm], -1))): probabilities, not logits")
    count += 1
    # Eqs. (2)-(4): the recursion, values and gradients
    graph_cases = [("complete graphs", None), ("agent 3 isolated in graph 1 (fp_-i = 0)", 3),
                   ("agent 2 inactive", "inactive")]
    for horizon in (1, 2, 3):
        for label, special in graph_cases:
            case = f"H={horizon} (model built with H=3), B=2, N=4, {label}"
            model = _tiny_intnet(3, 61 + horizon)
            B, N = 2, 4
            active = torch.ones(B, N, dtype=torch.bool)
            if special == "inactive":
                active[:, 2] = False
            allowed = intnet.comm_range_graph(torch.ones(B, N, N, dtype=torch.bool), active)
            graph1 = graph2 = allowed                            # everyone in range hears everyone ...
            if special is not None:                              # ... or two scheduled graphs
                graph1 = allowed * (torch.rand(B, N, N, generator=gen) < 0.7).float()
                graph2 = allowed * (torch.rand(B, N, N, generator=gen) < 0.7).float()
            if special == 3:
                graph1[:, 3, :] = 0.0
            inputs = dict(obs=torch.randn(B, N, 6, generator=gen), h=torch.randn(B, N, 8, generator=gen),
                          c=torch.randn(B, N, 8, generator=gen),
                          fingerprint=torch.softmax(torch.randn(B, N, 5, generator=gen), -1))
            weights = torch.randn(B, N, horizon, 5, generator=gen)
            results = []
            for fn in (answer.predict_intentions, reference.predict_intentions):
                model.zero_grad()
                leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
                if fn is answer.predict_intentions:
                    got = _call(case, fn, model, leaves["obs"], leaves["h"], leaves["c"], leaves["fingerprint"],
                                graph1, graph2, active, horizon)
                    if got is not None and getattr(got, "shape", None) == (B, N, horizon, 5) and got.requires_grad:
                        (got * weights).sum().backward()
                else:
                    got = fn(model, leaves["obs"], leaves["h"], leaves["c"], leaves["fingerprint"], graph1, graph2,
                             active, horizon)
                    (got * weights).sum().backward()
                grads = {name: (p.grad.clone() if p.grad is not None else torch.zeros_like(p))
                         for name, p in model.named_parameters()}
                grads.update({f"input {k}": (v.grad if v.grad is not None else torch.zeros_like(v)) for k, v in leaves.items()})
                results.append((got, grads))
            (got, got_grads), (want, want_grads) = results
            expect_close(case, "intentions", got, want,
                         "I = [fp^{t+H}, ..., fp^{t+1}] (latest first, Eq. 2); o_hat^{t+1} = f_obs(o^t, fp^{t-1}, "
                         "mean of the fp^{t-1} i received over graph1), then o_hat^{t+h} = f_obs(o_hat^{t+h-1}, ...); "
                         "each imagined step: encoder on o_hat, _round1 with the fingerprints, _round2 with ZERO "
                         "intentions of size model.cfg.horizon, policy softmax")
            if not got.requires_grad:
                raise Mismatch(f"case '{case}': the intentions carry no gradient",
                               "L_AC trains the encoder, the GATs and the heads through the imagined steps")
            for name, grad in want_grads.items():
                grad_hint = ("f_obs is trained by Eq. (6) alone: detach each predicted observation inside the "
                             "recursion (choice 9)") if ("obs_predictor" in name or name == "input obs") else \
                    "values match but gradients do not: which tensor did you detach (only o_hat should be)?"
                expect_close(case, f"gradient of {name}", got_grads[name], grad, grad_hint)
            count += 1
    return count


# ----------------------------------------------------------------------------------------------
# Exercise 7: one LiDAR ray against a rotated rectangle (env.lidar_scan)
# ----------------------------------------------------------------------------------------------
def _lidar_reference_scan(origin, center, heading, length, width, cells, max_range):
    """env.lidar_scan of one observer and one obstacle (whole-sector rays): (cells,) distances, centre ray."""
    import env

    one = lambda x: np.asarray(x, float).reshape(1, 1)  # noqa: E731
    scan = env.lidar_scan(np.asarray(origin, float)[None], np.zeros((1, 2)), np.asarray(center, float)[None, None],
                          np.zeros((1, 1, 2)), one(heading), one(length), one(width), np.ones((1, 1), bool),
                          cells=cells, maximum_range=max_range, highway_env_sector=False)
    offset = np.asarray(center, float) - np.asarray(origin, float)
    step = 2 * np.pi / cells
    center_ray = int(np.floor((np.arctan2(offset[1], offset[0]) + step / 2) / step)) % cells
    return scan[0, :, 0], center_ray


def _solution_lidar():
    def ray_distance(origin, angle, center, heading, length, width, max_range=80.0):
        # ray 0 of a scan in a frame rotated by -angle is this ray (lidar_scan's arithmetic is the same
        # in any frame it is given); enough rays that ray 0 is not the obstacle's centre ray, whose extra
        # centre reading is not ray geometry, unless the ray goes through the centre (then they agree)
        rotate = np.array([[np.cos(-angle), -np.sin(-angle)], [np.sin(-angle), np.cos(-angle)]])
        local = rotate @ (np.asarray(center, float) - np.asarray(origin, float))
        off_centre = abs(np.arctan2(local[1], local[0]))
        cells = 4 if off_centre < 1e-9 else int(min(2 ** np.ceil(np.log2(4 * np.pi / off_centre)), 2 ** 16))
        scan, _ = _lidar_reference_scan(np.zeros(2), local, heading - angle, length, width, max(cells, 4), max_range)
        return float(scan[0])

    return SimpleNamespace(ray_distance=ray_distance)


def _check_lidar(answer, reference) -> int:
    """Hand-made rays, then whole scans: ray k of env.lidar_scan against ray_distance at angle k * 2 pi / C.

    The reference is always env.lidar_scan itself (`reference` is only used for its pass in the tests).
    lidar_scan adds highway-env's extra "centre" reading (centre distance - width / 2) on the ray whose
    sector holds the obstacle's centre; that quirk is not the geometry this exercise is about, so that
    ray is skipped unless it passes exactly through the centre (where the two agree).
    """
    del reference
    rng = np.random.default_rng(7)
    L, W = 5.0, 2.0  # highway-env's vehicle size
    hand = [  # (case, origin, ray index, cells, centre, heading, length, width, hint)
        ("car 20 m ahead, same heading: hits its rear at 17.5 m", (0, 0), 0, 64, (20, 0), 0.0, L, W,
         "distance along the ray to where it enters the rectangle (here 20 - 5/2)"),
        ("car 20 m ahead, turned 90 deg: hits its side at 19 m", (0, 0), 0, 64, (20, 0), np.pi / 2, L, W,
         "rotate the ray into the rectangle's frame (by -heading) before the slab test"),
        ("car 20 m ahead, turned 45 deg: hits its corner first", (0, 0), 0, 64, (20, 0), np.pi / 4, L, W,
         "rotate the ray into the rectangle's frame (by -heading) before the slab test"),
        ("car 20 m behind the ray (ray points away): max range", (0, 0), 32, 64, (20, 0), 0.0, L, W,
         "the ray is a segment from the origin forwards (t in [0, 1] of origin + t * max_range * dir), not a line"),
        ("car 20 m ahead but 5 m to the side: a miss", (0, 0), 0, 64, (20, 5), 0.0, L, W,
         "a miss returns max_range: both slabs' t-intervals must overlap"),
        ("car 100 m ahead: beyond range", (0, 0), 0, 64, (100, 0), 0.0, L, W,
         "a hit further than max_range reads max_range"),
        ("car at 78 m (rear at 75.5 m, within the 80 m range)", (0, 0), 0, 64, (78, 0), 0.0, L, W,
         "the segment is max_range long: a hit at t * max_range with t <= 1 counts"),
        ("origin not at 0, ray 16 of 64 (straight up +y), car above", (10, -30), 16, 64, (10, -10), 0.3, L, W,
         "work relative to the origin; ray k points along k * 2 pi / cells"),
        ("long truck, 12 m x 2.5 m, diagonal ray 8 of 64", (0, 0), 8, 64, (30, 30), -np.pi / 4, 12.0, 2.5,
         "length runs along the heading, width across it"),
    ]
    count = 0
    for case, origin, k, cells, center, heading, length, width, hint in hand:
        scan, _ = _lidar_reference_scan(origin, center, heading, length, width, cells, 80.0)
        angle = k * (2 * np.pi / cells)
        got = _call(case, answer.ray_distance, np.asarray(origin, float), angle, np.asarray(center, float), heading,
                    length, width, 80.0)
        expect_close(case, f"ray_distance at angle {angle:.4f}", np.float64(got if got is not None else np.nan),
                     np.float64(scan[k]), hint, atol=1e-6)
        count += 1
    # random scenes of a 360-ray scan: every ray that hits, its neighbours, and a sample of the misses
    cells, step = 360, 2 * np.pi / 360
    for scene in range(12):
        origin = rng.uniform(-50, 50, 2)
        distance = rng.uniform(6, 76) if scene < 10 else rng.uniform(84, 120)  # keep the centre off the range edge
        direction = rng.uniform(-np.pi, np.pi)
        center = origin + distance * np.array([np.cos(direction), np.sin(direction)])
        heading, length, width = rng.uniform(-np.pi, np.pi), rng.uniform(3.5, 12), rng.uniform(1.6, 2.6)
        scan, center_ray = _lidar_reference_scan(origin, center, heading, length, width, cells, 80.0)
        case = (f"random scene {scene}: origin {np.round(origin, 2).tolist()}, centre {np.round(center, 2).tolist()}, "
                f"heading {heading:.3f}, {length:.2f} x {width:.2f} m")
        hits = np.flatnonzero(scan < 80.0)
        near = (hits[:, None] + np.arange(-3, 4)[None, :]).ravel() % cells
        rays = np.union1d(near, rng.choice(cells, 12, replace=False))
        for k in rays:
            if k == center_ray:
                continue  # highway-env's centre reading, see the docstring
            got = _call(case, answer.ray_distance, origin.copy(), float(k * step), center.copy(), heading, length, width, 80.0)
            expect_close(f"{case}, ray {int(k)}", "ray_distance", np.float64(got if got is not None else np.nan),
                         np.float64(scan[k]), "slab test in the rectangle's frame: t-interval per axis, "
                         "entry = max of the lows, hit when the intervals overlap each other and [0, 1]", atol=1e-6)
        count += 1
    return count


# ----------------------------------------------------------------------------------------------
# Experiment exercises: the command, the measured ranges, and a summary of the student's runs
# ----------------------------------------------------------------------------------------------
@dataclass
class Experiment:
    commands: list
    ranges: dict
    """metric -> (low, high) over this project's own runs of the commands (see exercises/README.md)"""
    note: str


EXPERIMENTS = {
    8: Experiment(
        commands=["python train.py --scenario merge --method intnet --horizon 1 --episodes 300 --streams 1 --table-v --seed S",
                  "python train.py --scenario merge --method intnet --horizon 2 --episodes 300 --streams 1 --table-v --seed S"],
        # measured (seeds 0, 1; exercises/README.md): first arrival 10.7-16.7, last-5 arrival 7.4-21.6,
        # collision 76.8-82.9, last entropy 1.506-1.570, density 0.506-0.523; the bands add a margin
        ranges={"first_arrival": (0.0, 30.0), "last5_arrival": (3.0, 30.0), "last5_collision": (65.0, 95.0),
                "last_entropy": (1.45, 1.61), "graph_density": (0.45, 0.60), "links_outside_range": (0.0, 0.0)},
        note="H = 1 and H = 2 share the bands: at 300 episodes they cannot be told apart"),
    9: Experiment(
        commands=["python train.py --scenario intersection --method intnet --episodes 300 --streams 1 --table-v --seed S",
                  "python train.py --scenario intersection --method intnet --no-scheduler --episodes 300 --streams 1 --table-v --seed S"],
        ranges={"links_outside_range": (0.0, 0.0)},
        note="graph density: 1.0 exactly without the scheduler, about 0.5 with it"),
}


def summarise_run(run_dir: str) -> dict:
    """The numbers the experiment exercises compare, from a run's progress.csv."""
    path = run_dir if run_dir.endswith(".csv") else os.path.join(run_dir, "progress.csv")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} has no update yet")
    col = lambda name, rs: [float(r[name]) for r in rs if r.get(name) not in (None, "", "nan")]  # noqa: E731
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    last = rows[-5:]
    return {"updates": len(rows), "episodes": int(float(rows[-1]["episodes"])), "wall_s": float(rows[-1]["wall_s"]),
            "first_arrival": float(rows[0]["arrival_rate"]), "last5_arrival": mean(col("arrival_rate", last)),
            "last5_collision": mean(col("collision_rate", last)), "last5_return": mean(col("team_return", last)),
            "first_entropy": float(rows[0]["entropy"]), "last_entropy": float(rows[-1]["entropy"]),
            "graph_density": mean(col("graph_density", rows)),
            "links_outside_range": max(col("links_outside_range", rows) or [0.0])}


def run_experiment(n: int, runs: list) -> Result:
    exp = EXPERIMENTS[n]
    lines = [f"exercise {n} is an experiment (see exercises/README.md). Run, one after another:"]
    lines += [f"    {c}" for c in exp.commands]
    lines.append(f"(seeds S = 0 and 1 give the README's ranges; {exp.note})")
    if not runs:
        lines.append(f"then: python -m exercises.check {n} --runs runs/<run A> runs/<run B> ...")
        return Result(True, "\n".join(lines))
    ok = True
    for run in runs:
        try:
            summary = summarise_run(run)
        except (OSError, ValueError, KeyError) as error:
            lines.append(f"{run}: cannot read progress.csv ({error})")
            ok = False
            continue
        density = summary["graph_density"]
        nosched = "nosched" in os.path.basename(os.path.normpath(run))
        lines.append(f"{run}: " + ", ".join(f"{k} {v:.4g}" for k, v in summary.items()))
        checks = dict(exp.ranges)
        if n == 9:
            checks["graph_density"] = (1.0, 1.0) if nosched else (0.45, 0.60)
        for metric, (low, high) in checks.items():
            value = summary[metric]
            if not (low - 1e-9 <= value <= high + 1e-9) and not math.isnan(value):
                ok = False
                lines.append(f"    outside the measured range: {metric} = {value:.4g}, measured {low:g}..{high:g}")
    lines.append("every run within the measured ranges" if ok else
                 "some numbers are outside what this project's runs gave: see the exercise's 'Normal' and "
                 "'Broken' paragraphs in exercises/README.md")
    return Result(ok, "\n".join(lines))


# ----------------------------------------------------------------------------------------------
# The table of exercises and the command line
# ----------------------------------------------------------------------------------------------
@dataclass
class Exercise:
    title: str
    module: str
    check: Callable
    solution: Callable
    names: list = field(default_factory=list)


EXERCISES = {
    1: Exercise("the 60 m communication mask", "ex01_comm_mask", _check_comm_mask, _solution_comm_mask,
                ["comm_range_mask"]),
    2: Exercise("CommNet's mean of in-range messages", "ex02_commnet_mean", _check_commnet, _solution_commnet,
                ["commnet_received"]),
    3: Exercise("Eq. (7): discounted returns and the masked A2C loss", "ex03_returns_a2c", _check_returns_a2c,
                _solution_returns_a2c, ["discounted_returns", "actor_critic_loss"]),
    4: Exercise("Eq. (5): attention over a masked graph", "ex04_gat_attention", _check_gat, _solution_gat,
                ["gat_attention"]),
    5: Exercise("hard Gumbel-softmax, straight-through", "ex05_straight_through", _check_straight_through,
                _solution_straight_through, ["straight_through_link"]),
    6: Exercise("Eqs. (1)/(4): fingerprint and recursive intention forecast", "ex06_intentions", _check_intentions,
                _solution_intentions, ["initial_fingerprint", "policy_fingerprint", "predict_intentions"]),
    7: Exercise("one LiDAR ray against a rotated rectangle", "ex07_lidar_ray", _check_lidar, _solution_lidar,
                ["ray_distance"]),
}


def solution(n: int):
    """The project's own implementation of exercise n, behind the stub's signatures."""
    return EXERCISES[n].solution()


def check(n: int, answer=None) -> Result:
    """Check exercise n: `answer` is any object with the stub's functions (default: the student's file)."""
    exercise = EXERCISES[n]
    path = os.path.join("exercises", exercise.module + ".py")
    try:
        if answer is None:
            answer = importlib.import_module(f"exercises.{exercise.module}")
        missing = [name for name in exercise.names if not callable(getattr(answer, name, None))]
        if missing:
            raise Mismatch(f"{path} has no function {', '.join(missing)}", "keep the stub's function names")
        cases = exercise.check(answer, solution(n))
    except NotImplementedError:
        return Result(False, f"exercise {n} ({exercise.title}): NOT DONE\n"
                             f"    a function still raises NotImplementedError: fill in the YOUR CODE HERE box in {path}")
    except Mismatch as m:
        text = f"exercise {n} ({exercise.title}): FAIL\n    {m.what}"
        if m.hint:
            text += f"\n    hint: {m.hint}"
        return Result(False, text)
    except Exception as error:  # an import error in the student's file, say
        return Result(False, f"exercise {n} ({exercise.title}): FAIL\n    {type(error).__name__}: {error}")
    return Result(True, f"exercise {n} ({exercise.title}): PASS ({cases} cases)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m exercises.check", description=__doc__.split("\n")[0])
    parser.add_argument("exercise", nargs="?", help="exercise number (1-9) or 'all'")
    parser.add_argument("--solution", action="store_true", help="check the project's own code instead of your file")
    parser.add_argument("--runs", nargs="*", default=[], help="experiments: run folders to compare with the ranges")
    args = parser.parse_args(argv)
    if args.exercise is None:
        for n, ex in EXERCISES.items():
            print(f"{n}. {ex.title} (exercises/{ex.module}.py)")
        for n in EXPERIMENTS:
            print(f"{n}. experiment (see exercises/README.md)")
        print("usage: python -m exercises.check N [--solution]")
        return 0
    numbers = list(EXERCISES) if args.exercise == "all" else None
    if numbers is None:
        try:
            numbers = [int(args.exercise)]
        except ValueError:
            parser.error(f"exercise must be a number or 'all', got {args.exercise!r}")
        if numbers[0] not in EXERCISES and numbers[0] not in EXPERIMENTS:
            parser.error(f"no exercise {numbers[0]}; there are {min(EXERCISES)}..{max(EXPERIMENTS)}")
    ok = True
    for n in numbers:
        if n in EXPERIMENTS:
            result = run_experiment(n, args.runs)
        else:
            result = check(n, solution(n) if args.solution else None)
        print(result.text)
        ok = ok and result.passed
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
