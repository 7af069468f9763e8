import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hvd_adapters import objectives as obj
from hvd_adapters.weights import sample_weights


def test_chunk_td_target_hand_computed():
    r = torch.tensor([1.0, 0.5, -0.002])
    v_next = torch.tensor([2.0, 2.0, 3.0])
    done = torch.tensor([False, True, False])
    disc = torch.tensor([0.9**3, 0.9**2, 1.0])
    y = obj.chunk_td_target(r, v_next, done, disc)
    assert y.tolist() == pytest.approx([1.0 + 0.729 * 2.0, 0.5, -0.002 + 3.0])


def test_q_loss_sums_levels_and_averages_samples():
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    y = torch.tensor([1.0, 1.0])
    # sample 0: 0 + 1 + 4 = 5; sample 1: 1 + 1 + 1 = 3 -> mean 4
    assert obj.q_loss(q, y).item() == pytest.approx(4.0)


def test_value_loss_hand_computed():
    qt = torch.tensor([[0.5, -0.5]])
    v = torch.tensor([0.0])
    alpha = 2.0
    expect = sum(math.exp(alpha * u) - alpha * u - 1 for u in (0.5, -0.5))
    assert obj.value_loss(qt, v, alpha).item() == pytest.approx(expect, rel=1e-6)


def test_value_loss_is_zero_at_zero_advantage_and_finite_far_out():
    assert obj.value_loss(torch.zeros(3, 2), torch.zeros(3)).item() == 0.0
    big = obj.value_loss(torch.full((1, 1), 1e4), torch.zeros(1))
    assert torch.isfinite(big)
    v = torch.zeros(1, requires_grad=True)
    obj.value_loss(torch.full((1, 1), 1e4), v).backward()
    assert torch.isfinite(v.grad).all() and v.grad.item() < 0  # still pushes V up


def test_weights_hand_computed():
    u = torch.tensor([1.0, -1.0, 0.3])
    alpha = 1.5
    expect = [alpha * abs(math.exp(alpha * x) - 1) / abs(x) for x in u.tolist()]
    assert obj.eq7_weights(u, alpha).tolist() == pytest.approx(expect, rel=1e-5)


def test_weights_limit_at_zero_advantage():
    for alpha in (0.5, 1.0, 3.0):
        w = obj.eq7_weights(torch.tensor([0.0, 1e-9, -1e-9, 1e-6]), alpha)
        assert w.tolist() == pytest.approx([alpha**2] * 4, rel=1e-5)


def test_weights_are_continuous_across_the_small_branch():
    x = torch.tensor([obj.SMALL_X * 0.999, obj.SMALL_X * 1.001], dtype=torch.float64)
    w = obj.eq7_weights(x, 1.0)
    assert abs(w[0] - w[1]).item() < 1e-6


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False),
       st.floats(min_value=0.05, max_value=5.0))
def test_weights_finite_and_clipped_for_large_advantages(u, alpha):
    w = obj.eq7_weights(torch.tensor([u], dtype=torch.float32), alpha, weight_clip=50.0)
    assert torch.isfinite(w).all()
    assert 0 <= w.item() <= 50.0


@settings(max_examples=100, deadline=None)
@given(st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_value_loss_finite_everywhere(u):
    loss = obj.value_loss(torch.tensor([[u]]), torch.zeros(1))
    assert torch.isfinite(loss) and loss.item() >= 0


def test_weights_grow_with_advantage():
    w = obj.eq7_weights(torch.linspace(-3, 3, 13), 1.0)
    assert (w[1:] > w[:-1]).all()


def test_per_element_weights_broadcast_by_level():
    lw = torch.tensor([[1.0, 2.0, 3.0]])
    lod = torch.tensor([0, 0, 1, 2, -1])
    w = obj.per_element_weights(lw, lod, horizon=2)
    assert w.shape == (1, 2, 5)
    assert w[0, 1].tolist() == [1.0, 1.0, 2.0, 3.0, 1.0]


def test_policy_loss_splits_rl_and_bc():
    loss = torch.tensor([[[1.0, 3.0]], [[2.0, 2.0]]])  # [B=2, T=1, D=2]
    w = torch.tensor([[[2.0, 0.0]], [[1.0, 1.0]]])
    expert = torch.tensor([False, True])
    total, l_rl, l_bc = obj.policy_loss(loss, w, expert, beta=0.5)
    assert l_rl.item() == pytest.approx((2 + 0 + 2 + 2) / 4)
    assert l_bc.item() == pytest.approx(2.0)
    assert total.item() == pytest.approx(1.5 + 0.5 * 2.0)


def test_policy_loss_with_unit_weights_is_the_mean():
    loss = torch.rand(3, 4, 5)
    no_done = torch.zeros(3, dtype=torch.bool)
    total, _, _ = obj.policy_loss(loss, torch.ones_like(loss), no_done, 0.0)
    assert total.item() == pytest.approx(loss.mean().item())


def test_policy_loss_mask_drops_padding():
    loss = torch.ones(1, 2, 1)
    loss[0, 1] = 100.0
    mask = torch.tensor([[[1.0], [0.0]]])
    total, _, _ = obj.policy_loss(loss, torch.ones_like(loss), torch.tensor([False]), 0.0, mask)
    assert total.item() == pytest.approx(1.0)


def test_sample_weights_reproduce_eq10_in_expectation():
    """Drawing b in proportion to s_b, its elements weighted by c / s_b, has Eq. 10's value
    over the whole set (policy_sampling "weighted")."""
    gen = torch.Generator().manual_seed(0)
    n, t, d, beta = 12, 3, 5, 1.5
    level_weights = torch.rand(n, 2, generator=gen) * 2
    level_weights[5] = 0.0  # a sample the weights drop
    level_of_dim = torch.tensor([0, 0, 1, 1, -1])
    is_expert = torch.tensor([True] * 4 + [False] * 8)
    loss = torch.rand(n, t, d, generator=gen)
    w = obj.per_element_weights(level_weights, level_of_dim, t)
    eq10, _, _ = obj.policy_loss(loss, w, is_expert, beta)  # a batch of every sample
    s, bc_term = sample_weights(level_weights, level_of_dim, is_expert, beta)
    assert torch.isclose(s.mean(), torch.tensor(1.0))
    assert torch.equal(bc_term, beta * is_expert.float() / (4 / 12))
    c = (w + bc_term.view(-1, 1, 1)) / s.view(-1, 1, 1)
    drawn = (s / s.sum() * (c * loss).mean((1, 2))).sum()
    assert torch.isclose(drawn, eq10)
    # the dropped sample keeps only its ignored dim's weight 1 of 5 dims: 0.2 before the
    # scaling to mean 1
    raw = w.mean((1, 2)) + bc_term
    assert torch.isclose(s[5], torch.tensor(0.2) / raw.mean())


def test_ema_update():
    a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = a.weight.detach().clone()
    obj.ema_update(a, b, 0.25)
    assert torch.allclose(a.weight, 0.75 * before + 0.25 * b.weight)
