"""TAP (eq. 12–14) against hand-computed values."""

import math

import pytest
import torch

from mambavo.train.tap import TrendingAwarePenalty, gradient_norms, trend_factor


def test_trend_factor_hand_values():
    assert trend_factor([2.0, 2.0, 2.0, 2.0]) == pytest.approx(math.e)
    # current 1, mean of (4, 2, 1, 1) = 2 -> exp(1/2)
    assert trend_factor([4.0, 2.0, 1.0, 1.0]) == pytest.approx(math.exp(0.5))
    assert trend_factor([3.0]) == pytest.approx(math.e)
    with pytest.raises(ValueError):
        trend_factor([])


def test_balance_uses_last_four_iterations():
    tap = TrendingAwarePenalty(grad_weight=False, history_balance=True)
    pose = [1.0, 1.0, 1.0, 0.5, 0.25]
    match = [1.0, 2.0, 3.0, 2.0, 1.0]
    out = [tap.balance(p, m) for p, m in zip(pose, match)]
    assert out[0] == pytest.approx((math.e, math.e, 1.0))
    # iteration 3: Λ_match = exp(2 / 2), Λ_pose = exp(0.5 / 0.875)
    lm, lp, lam = out[3]
    assert lm == pytest.approx(math.e)
    assert lp == pytest.approx(math.exp(0.5 / 0.875))
    assert lam == pytest.approx(math.exp(1 - 0.5 / 0.875))
    # iteration 4: the first values drop out: match (2,3,2,1) mean 2; pose (1,1,.5,.25)
    lm, lp, lam = out[4]
    assert lm == pytest.approx(math.exp(1 / 2))
    assert lp == pytest.approx(math.exp(0.25 / 0.6875))
    assert lam == pytest.approx(math.exp(0.5 - 0.25 / 0.6875))


def _losses(a, b, scale_match=1.0):
    l_pose = 3 * a[0] + 4 * a[1] + 100 * b[0]          # ∇_a = (3, 4), b: pose only
    l_match = scale_match * 2 * a[0]                   # ∇_a = (2, 0), b: unused
    return l_pose, l_match


def test_gradient_weight_over_shared_parameters():
    a = torch.zeros(2, requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    lp, lm = _losses(a, b)
    npose, nmatch, nshared = gradient_norms(lp, lm, [a, b])
    assert (npose, nmatch, nshared) == (pytest.approx(5.0), pytest.approx(2.0), 1)
    tap = TrendingAwarePenalty(grad_weight=True, history_balance=False, grad_every=50)
    total, stats = tap.combine(lp, lm, params=[a, b])
    assert stats["grad_weight"] == pytest.approx(2.5)
    total.backward()
    # dL/da = ∇pose + Λ g ∇match = (3, 4) + 2.5 (2, 0)
    assert a.grad.tolist() == pytest.approx([8.0, 4.0])
    assert b.grad.tolist() == pytest.approx([100.0])


def test_gradient_weight_recomputed_every_50_iterations():
    tap = TrendingAwarePenalty(grad_weight=True, history_balance=False, grad_every=50)
    a = torch.zeros(2, requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    gs = []
    for it in range(101):
        scale = 1.0 if it < 50 else (4.0 if it < 100 else 0.5)
        lp, lm = _losses(a, b, scale)
        _, stats = tap.combine(lp, lm, params=[a, b] if tap.due() else None)
        gs.append(stats["grad_weight"])
    assert gs[0] == gs[49] == pytest.approx(2.5)      # held between recomputations
    assert gs[50] == gs[99] == pytest.approx(5 / 8)   # ‖∇match‖ = 8 from iteration 50
    assert gs[100] == pytest.approx(5.0)              # ‖∇match‖ = 1 from iteration 100


def test_total_loss_hand_value_and_ablations():
    def run(gw, hb):
        tap = TrendingAwarePenalty(grad_weight=gw, history_balance=hb, grad_every=50)
        a = torch.zeros(2, requires_grad=True)
        b = torch.zeros(1, requires_grad=True)
        vals = []
        for lp_v, lm_v in [(1.0, 1.0), (0.5, 1.0)]:
            lp = _losses(a, b)[0] + lp_v      # value lp_v, gradient as above
            lm = _losses(a, b)[1] + lm_v
            total, stats = tap.combine(lp, lm, params=[a, b])
            vals.append((float(total.detach()), stats))
        return vals
    # iteration 1: Λ_match = exp(1/1) , Λ_pose = exp(0.5/0.75)
    lam = math.exp(1.0 - 0.5 / 0.75)
    both = run(True, True)
    assert both[1][1]["lambda"] == pytest.approx(lam)
    assert both[1][0] == pytest.approx(0.5 + lam * 2.5 * 1.0)
    assert both[1][1]["loss"] == pytest.approx(both[1][0])
    no_g = run(False, True)
    assert no_g[1][1]["grad_weight"] == 1.0
    assert no_g[1][0] == pytest.approx(0.5 + lam * 1.0)
    no_h = run(True, False)
    assert no_h[1][1]["lambda"] == 1.0
    assert no_h[1][0] == pytest.approx(0.5 + 2.5)
    neither = run(False, False)
    assert neither[1][0] == pytest.approx(1.5)


def test_state_dict_round_trip_and_bad_arguments():
    tap = TrendingAwarePenalty(grad_every=3)
    a = torch.zeros(2, requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    for v in (1.0, 2.0, 0.5):
        lp, lm = _losses(a, b)
        tap.combine(lp + v, lm + 2 * v, params=[a, b])
    other = TrendingAwarePenalty(grad_every=3)
    other.load_state_dict(tap.state_dict())
    lp, lm = _losses(a, b)
    t1, s1 = tap.combine(lp + 1.5, lm + 1.0, params=[a, b])
    t2, s2 = other.combine(lp + 1.5, lm + 1.0, params=[a, b])
    assert s1 == s2 and float(t1.detach()) == float(t2.detach())
    with pytest.raises(ValueError):
        TrendingAwarePenalty(grad_every=0)
    with pytest.raises(ValueError):
        TrendingAwarePenalty(history=0)
    with pytest.raises(TypeError):
        tap.combine(1.0, torch.zeros(()))
    fresh = TrendingAwarePenalty()
    with pytest.raises(ValueError):
        fresh.combine(torch.zeros((), requires_grad=True), torch.zeros((), requires_grad=True))
