"""The coursework checker (exercises/check.py) can pass and can fail.

Every stub as shipped fails its check; every check passes on the project's own implementation; and
every check fails on a plausible wrong answer (so a checker that only notices NotImplementedError,
or compares nothing, is caught). A correct answer written from the stubs' docstrings alone passes
(the exercise can be done), and the experiment summaries flag a run outside the measured ranges.
"""

import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import intnet
from exercises import check

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IMPLEMENTATION = sorted(check.EXERCISES)


@pytest.mark.parametrize("n", IMPLEMENTATION)
def test_stub_as_shipped_fails(n):
    result = check.check(n)
    assert not result.passed
    assert "NOT DONE" in result.text and "YOUR CODE HERE" in result.text


@pytest.mark.parametrize("n", IMPLEMENTATION)
def test_check_passes_on_the_projects_implementation(n):
    result = check.check(n, check.solution(n))
    assert result.passed, result.text


# ----------------------------------------------------------------------------------------------
# Plausible wrong answers, each built from the project's function with one mistake
# ----------------------------------------------------------------------------------------------
def _strict_range(positions, active, comm_range=60.0):
    """`<` instead of `<=`: the boundary case must catch it."""
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    mask = (distance < comm_range) & active[:, None] & active[None, :]
    np.fill_diagonal(mask, False)
    return mask


def _with_self_message(messages, comm_mask, active):
    graph = intnet.comm_range_graph(comm_mask, active) + torch.eye(active.shape[-1])
    return intnet.masked_mean_messages(messages, graph)


def _loss_without_detach(log_prob, value, returns, mask, value_coeff):
    mask = mask.float()
    advantage = returns - value                                # the mistake: the actor term trains V too
    steps = (mask.sum(-1) > 0).sum().clamp(min=1)
    return (-(advantage * log_prob * mask).sum() + value_coeff * (advantage.pow(2) * mask).sum()) / steps


def _gat_masked_fill(h, W, a, adj):
    """Eq. (5) with -inf on closed links: right on 0/1 graphs, but no gradient reaches adj (part B)."""
    Wh = h @ W
    f_out = W.shape[-1]
    e = F.leaky_relu(Wh @ a[..., :f_out, None] + (Wh @ a[..., f_out:, None]).transpose(-1, -2), 0.2)
    keep = (adj > 0) | torch.eye(h.shape[-2], dtype=torch.bool)
    alpha = torch.softmax(e.masked_fill(~keep, float("-inf")), dim=-1)
    return alpha @ Wh, alpha


def _link_rounding(logits, noise, temperature=1.0):
    perturbed = logits + noise
    soft = torch.softmax(perturbed / temperature, -1)[..., 1]
    hard = (perturbed[..., 1] > perturbed[..., 0]).float()
    return hard + soft - soft.detach()                         # off by one rounding step for some values


def _forecast(detach: bool):
    """The recursion of Eq. (4) written from the stub's docstring; detach=False is the mistake."""
    def predict_intentions(model, obs, h, c, fingerprint, graph1, graph2, active, horizon):
        no_intentions = obs.new_zeros(*obs.shape[:-1], model.cfg.horizon, model.n_actions)
        predicted, fp, future = obs, fingerprint, []
        for _ in range(horizon):
            predicted = model.obs_predictor(predicted, fp, intnet.masked_mean_messages(fp, graph1))
            predicted = predicted.detach() if detach else predicted
            h, c = model.encoder(predicted, h, c)
            comm = model._round2(model._round1(h, fp, graph1), no_intentions, graph2, active)
            fp = torch.softmax(model.heads.policy(torch.cat([h, comm], -1)), -1)
            future.insert(0, fp)
        return torch.stack(future, dim=-2)
    return predict_intentions


def _wrong(n):
    """(answer with one mistake, a phrase its failure message must contain)."""
    sol = check.solution(n)
    if n == 1:
        return SimpleNamespace(comm_range_mask=_strict_range), "exactly 60 m"
    if n == 2:
        return SimpleNamespace(commnet_received=_with_self_message), "no self-message"
    if n == 3:
        return SimpleNamespace(discounted_returns=sol.discounted_returns, actor_critic_loss=_loss_without_detach), \
            "detach the advantage"
    if n == 4:
        return SimpleNamespace(gat_attention=_gat_masked_fill), "part B"
    if n == 5:
        return SimpleNamespace(straight_through_link=_link_rounding), "EXACTLY"
    if n == 6:
        return SimpleNamespace(initial_fingerprint=sol.initial_fingerprint, policy_fingerprint=sol.policy_fingerprint,
                               predict_intentions=_forecast(detach=False)), "choice 9"
    if n == 7:  # the heading ignored: the rectangle is taken axis-aligned
        return SimpleNamespace(ray_distance=lambda o, ang, c, heading, length, width, r=80.0:
                               sol.ray_distance(o, ang, c, 0.0, length, width, r)), "turned 90 deg"
    raise KeyError(n)


@pytest.mark.parametrize("n", IMPLEMENTATION)
def test_check_fails_on_a_plausible_wrong_answer(n):
    answer, phrase = _wrong(n)
    result = check.check(n, answer)
    assert not result.passed
    assert "FAIL" in result.text and phrase in result.text, result.text
    assert "hint:" in result.text


def test_a_student_answer_from_the_docstring_passes():
    """Exercises 1 and 6 solved from their stubs' docstrings (not by calling the project) pass."""
    def comm_range_mask(positions, active, comm_range=60.0):
        distance = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
        mask = (distance <= comm_range) & active[:, None] & active[None, :]
        np.fill_diagonal(mask, False)
        return mask

    assert check.check(1, SimpleNamespace(comm_range_mask=comm_range_mask)).passed
    answer = SimpleNamespace(initial_fingerprint=lambda b, n, a: torch.full((b, n, a), 1.0 / a),
                             policy_fingerprint=lambda model, h, comm: torch.softmax(
                                 model.heads.policy(torch.cat([h, comm], -1)), -1),
                             predict_intentions=_forecast(detach=True))
    result = check.check(6, answer)
    assert result.passed, result.text


def test_command_line_exit_codes(capsys):
    """exercises/README.md's first step: the stub of exercise 1 fails (exit 1), the project's code passes (exit 0)."""
    stub = subprocess.run([sys.executable, "-m", "exercises.check", "1"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert stub.returncode == 1 and "NOT DONE" in stub.stdout
    assert check.main(["1", "--solution"]) == 0 and "PASS" in capsys.readouterr().out


def _progress(path, rows):
    header = ("update,episodes,wall_s,arrival_rate,collision_rate,team_return,entropy,graph_density,"
              "links_outside_range,replay_logprob_err")
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in row) for row in rows) + "\n")


def test_experiment_summary_flags_a_run_outside_the_ranges(tmp_path, capsys):
    normal, broken = tmp_path / "merge__intnet-H1__0", tmp_path / "merge__intnet__0"
    normal.mkdir(), broken.mkdir()
    _progress(normal / "progress.csv", [(u, 25 * u, 8.0 * u, 10.0, 85.0, 5.0, 1.60, 0.5, 0, 2e-7) for u in range(1, 13)])
    # a policy collapsed onto one action (entropy near 0) and a graph that crosses the range: broken
    _progress(broken / "progress.csv", [(u, 25 * u, 8.0 * u, 10.0, 85.0, 5.0, 0.05, 0.5, 3, 2e-7) for u in range(1, 13)])
    assert check.run_experiment(8, [str(normal)]).passed
    result = check.run_experiment(8, [str(normal), str(broken)])
    assert not result.passed
    assert "last_entropy" in result.text and "links_outside_range" in result.text
    assert check.main(["9"]) == 0 and "--no-scheduler" in capsys.readouterr().out


def _self_link(positions, active, comm_range=60.0):
    """The diagonal left True (a CAV in range of itself)."""
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    return (distance <= comm_range) & active[:, None] & active[None, :]


def _ignores_inactive(positions, active, comm_range=60.0):
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    mask = distance <= comm_range
    np.fill_diagonal(mask, False)
    return mask


@pytest.mark.parametrize("wrong, words", [(_self_link, "diagonal"), (_strict_range, "boundary"),
                                          (_ignores_inactive, "active")])
def test_comm_mask_hint_names_the_property_the_failing_entry_tests(wrong, words):
    """Each mistake gets the hint for its own property, whichever case it first fails on (a self-link
    fails on the boundary case first, and must not be told about the boundary)."""
    result = check.check(1, SimpleNamespace(comm_range_mask=wrong))
    assert not result.passed
    hint = [line for line in result.text.splitlines() if "hint" in line]
    assert hint and words in hint[0], result.text
