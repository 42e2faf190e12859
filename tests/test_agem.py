"""A-GEM, eq. (9)-(11): the projection's closed-form properties and that it forgets less than fine-tuning."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from llpl.learn.agem import AgemConfig, agem_fit, project_gradient

# magnitudes 0 or >= 1e-3: subnormal products would only test floating-point underflow
finite = st.one_of(st.just(0.0), st.floats(1e-3, 1e3), st.floats(-1e3, -1e-3))
vec = st.integers(1, 12).flatmap(
    lambda n: st.tuples(arrays(np.float64, n, elements=finite), arrays(np.float64, n, elements=finite))
)


@settings(max_examples=200, deadline=None)
@given(vec)
def test_agem_projection_never_opposes_reference(pair):
    g, g_ref = (torch.as_tensor(a) for a in pair)
    gt = project_gradient(g, g_ref)
    scale = float(torch.linalg.norm(g) * torch.linalg.norm(g_ref))
    assert float(torch.dot(gt, g_ref)) >= -1e-9 * scale - 1e-12


@settings(max_examples=200, deadline=None)
@given(vec)
def test_agem_projection_is_identity_when_gradients_agree(pair):
    g, g_ref = (torch.as_tensor(a) for a in pair)
    if float(torch.dot(g, g_ref)) >= 0:
        assert torch.equal(project_gradient(g, g_ref), g)


@settings(max_examples=200, deadline=None)
@given(vec)
def test_agem_projection_removes_exactly_the_opposing_component(pair):
    """When projected, g~ lies on the constraint's boundary (g~ . g_ref = 0) and g - g~ is parallel to g_ref:
    that is the closest point of the half-space to g (eq. 10)."""
    g, g_ref = (torch.as_tensor(a) for a in pair)
    ref_sq = float(torch.dot(g_ref, g_ref))
    if ref_sq < 1e-6 or float(torch.dot(g, g_ref)) >= 0:
        return
    gt = project_gradient(g, g_ref)
    scale = float(torch.linalg.norm(g) * torch.linalg.norm(g_ref))
    assert abs(float(torch.dot(gt, g_ref))) <= 1e-9 * scale
    d = g - gt
    # d = c * g_ref: its component orthogonal to g_ref vanishes
    c = float(torch.dot(d, g_ref)) / ref_sq
    assert torch.allclose(d, c * g_ref, atol=1e-9 * (float(torch.linalg.norm(g)) + 1))
    assert c < 0


def test_agem_projection_hand_computed_2d():
    # g = (1, -1), g_ref = (0, 1): g . g_ref = -1 < 0 -> g~ = g - (-1/1) (0, 1) = (1, 0)
    gt = project_gradient(torch.tensor([1.0, -1.0]), torch.tensor([0.0, 1.0]))
    assert torch.allclose(gt, torch.tensor([1.0, 0.0]))
    # g = (-2, 0), g_ref = (1, 1): g . g_ref = -2, |g_ref|^2 = 2 -> g~ = (-2, 0) + (1, 1) = (-1, 1)
    gt = project_gradient(torch.tensor([-2.0, 0.0]), torch.tensor([1.0, 1.0]))
    assert torch.allclose(gt, torch.tensor([-1.0, 1.0]))
    # the boundary v . g_ref = 0 is v = (-a, a); |v - g|^2 = (2 - a)^2 + a^2 is smallest at a = 1, value 2
    assert float(((gt - torch.tensor([-2.0, 0.0])) ** 2).sum()) == pytest.approx(2.0)
    # exactly opposite: g = -g_ref -> projected to zero
    assert torch.allclose(
        project_gradient(torch.tensor([-3.0, -4.0]), torch.tensor([3.0, 4.0])), torch.zeros(2)
    )
    # orthogonal (g . g_ref == 0): no projection
    g = torch.tensor([1.0, 0.0])
    assert project_gradient(g, torch.tensor([0.0, 5.0])) is g


def test_agem_projection_guard_for_vanishing_reference():
    g = torch.tensor([1.0, -1.0])
    assert project_gradient(g, torch.tensor([0.0, -1e-8])) is g  # |g_ref|^2 = 1e-16 < eps
    assert project_gradient(g, torch.zeros(2)) is g
    assert torch.isfinite(project_gradient(g, torch.tensor([0.0, -1e-7]), eps=1e-20)).all()


def test_agem_config_rejects_unknown_optimiser():
    with pytest.raises(ValueError, match="optimiser"):
        AgemConfig(optimiser="rmsprop")


def _net(seed: int) -> torch.nn.Module:
    torch.manual_seed(seed)
    return torch.nn.Sequential(
        torch.nn.Linear(1, 32),
        torch.nn.Tanh(),
        torch.nn.Linear(32, 32),
        torch.nn.Tanh(),
        torch.nn.Linear(32, 1),
    )


def _fit_plain(net, x, y, epochs, lr, g):
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    for _ in range(epochs):
        perm = torch.randperm(len(y), generator=g)
        for i in range(0, len(y), 64):
            b = perm[i : i + 64]
            loss = ((net(x[b]).reshape(-1) - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()


def _mse(net, x, y):
    with torch.no_grad():
        return float(((net(x).reshape(-1) - y) ** 2).mean())


def _two_tasks(n_b: int = 200):
    """Task A: y = sin(3x) on x in [-2, 0]; task B: y = 1 - |x| on x in [0, 2]; a network trained on A."""
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    xa = -2.0 * torch.rand(200, 1, generator=g)
    ya = torch.sin(3 * xa).reshape(-1)
    xb = 2.0 * torch.rand(n_b, 1, generator=g)
    yb = (1.0 - xb.abs()).reshape(-1)
    base = _net(0)
    _fit_plain(base, xa, ya, 100, 3e-3, g)
    return xa, ya, xb, yb, base


def test_agem_fit_steps_along_the_projected_gradient_hand_computed():
    """One SGD step of a linear model: w0 = 0, the new sample x = (1, 0), y = 1 gives g = (-2, 0); the memory
    sample x = (1, 1), y = -1 gives g_ref = (2, 2); g . g_ref = -4 < 0, so g~ = g + 4/8 g_ref = (-1, 1) and
    w1 = w0 - 0.1 g~ = (0.1, -0.1). The plain step, (0.2, 0), would raise the memory's loss. (Writing g
    instead of g~ into the step had been caught only by the statistical forgetting test.)"""
    net = torch.nn.Linear(2, 1, bias=False).double()
    with torch.no_grad():
        net.weight.zero_()
    x_new, y_new = np.array([[1.0, 0.0]]), np.array([1.0])
    x_mem, y_mem = np.array([[1.0, 1.0]]), np.array([-1.0])
    stats = agem_fit(net, x_new, y_new, x_mem, y_mem, AgemConfig(epochs=1, lr=0.1, batch_size=1))
    assert stats["steps"] == 1 and stats["projections"] == 1
    np.testing.assert_allclose(net.weight.detach().numpy(), [[0.1, -0.1]], atol=1e-15)
    # with an empty memory the step is the plain gradient's
    net2 = torch.nn.Linear(2, 1, bias=False).double()
    with torch.no_grad():
        net2.weight.zero_()
    agem_fit(net2, x_new, y_new, np.zeros((0, 2)), np.zeros(0), AgemConfig(epochs=1, lr=0.1, batch_size=1))
    np.testing.assert_allclose(net2.weight.detach().numpy(), [[0.2, 0.0]], atol=1e-15)


def test_agem_forgets_less_than_plain_fine_tuning():
    """Task A: y = sin(3x) on x in [-2, 0]; task B: y = 1 - |x| on x in [0, 2] (a different region and shape).
    After learning A, learning B with A-GEM and a 10% memory of A keeps A's loss much lower than fine-tuning
    with the same optimiser, step size and epochs."""
    xa, ya, xb, yb, base = _two_tasks()
    loss_a0 = _mse(base, xa, ya)
    assert loss_a0 < 0.02

    ft = _net(0)
    ft.load_state_dict(base.state_dict())
    _fit_plain(ft, xb, yb, 30, 3e-3, torch.Generator().manual_seed(1))

    ag = _net(0)
    ag.load_state_dict(base.state_dict())
    mem = torch.randperm(200, generator=torch.Generator().manual_seed(2))[:20]
    cfg = AgemConfig(epochs=30, batch_size=64, memory_batch_size=20, lr=3e-3)
    stats = agem_fit(ag, xb, yb, xa[mem], ya[mem], cfg, torch.Generator().manual_seed(1))

    forget_ft = _mse(ft, xa, ya) - loss_a0
    forget_ag = _mse(ag, xa, ya) - loss_a0
    assert stats["steps"] == 30 * 4
    assert stats["projections"] > 0
    # measured: fine-tuning +3.8, A-GEM +0.31 (seed 0)
    assert forget_ag < 0.25 * forget_ft
    # and it still learned the new task
    assert _mse(ag, xb, yb) < 0.5 * _mse(base, xb, yb)


def test_agem_fit_is_deterministic_given_the_generator():
    x = torch.linspace(-1, 1, 200).reshape(-1, 1)
    y = x.reshape(-1) ** 2
    out = []
    for _ in range(2):
        net = _net(3)
        agem_fit(
            net, x, y, x[:20], y[:20], AgemConfig(epochs=3, batch_size=32), torch.Generator().manual_seed(7)
        )
        out.append(torch.cat([p.detach().reshape(-1) for p in net.parameters()]))
    assert torch.equal(out[0], out[1])


def test_agem_fit_with_empty_memory_is_fine_tuning():
    x = torch.linspace(-1, 1, 64).reshape(-1, 1)
    y = x.reshape(-1)
    net = _net(4)
    stats = agem_fit(net, x, y, torch.zeros(0, 1), torch.zeros(0), AgemConfig(epochs=2, batch_size=32))
    assert stats["steps"] == 4 and stats["projections"] == 0 and stats["loss_mem"] == []


def _params(net):
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()])


def test_epoch_selection_keeps_the_best_validated_epoch_within_the_memory_bound():
    """Learning task B from task A's network (the setting above): with B's own validation data an epoch
    after the start is kept and it is the validation minimum; with validation labels of the opposite sign no
    epoch helps and the network is left as it was; a memory bound of zero rise keeps only epochs that did not
    raise the memory loss."""
    xa, ya, xb, yb, base = _two_tasks(n_b=240)
    mem = torch.randperm(200, generator=torch.Generator().manual_seed(2))[:20]
    cfg = AgemConfig(epochs=20, batch_size=64, memory_batch_size=20, lr=3e-3)

    def run(val_y, tolerance=None):
        net = _net(0)
        net.load_state_dict(base.state_dict())
        stats = agem_fit(net, xb[:200], yb[:200], xa[mem], ya[mem], cfg, torch.Generator().manual_seed(1),
                         validation=(xb[200:], val_y), memory_tolerance=tolerance)  # fmt: skip
        return net, stats

    net, stats = run(yb[200:])
    k = stats["best_epoch"]
    assert len(stats["val_mse"]) == cfg.epochs + 1 and k > 0
    assert stats["val_mse"][k] == min(stats["val_mse"]) < stats["val_mse"][0]
    assert _mse(net, xb[200:], yb[200:]) == pytest.approx(stats["val_mse"][k], rel=1e-5)

    with torch.no_grad():  # the mirror image of B about the starting network: learning B moves away from it
        mirror = 2.0 * base(xb[200:]).reshape(-1) - yb[200:]
    net, stats = run(mirror)
    assert stats["best_epoch"] == 0 and torch.equal(_params(net), _params(base))

    mem0 = _mse(base, xa[mem], ya[mem])
    net, stats = run(yb[200:], tolerance=(0.0, 0.0))
    assert _mse(net, xa[mem], ya[mem]) <= mem0 + 1e-7


def test_the_epoch_kept_is_the_lowest_validation_mse_within_the_memory_bound_checked_lazily():
    """`_select_epoch` against hand-made epochs: the memory is checked in the order of the validation MSE
    and only until one epoch meets the bound; ties go to the earliest epoch; nothing better than epoch 0
    (or nothing within the bound) keeps epoch 0."""
    from llpl.learn.agem import _select_epoch

    net = torch.nn.Linear(1, 1, bias=False)
    x_mem, y_mem = torch.ones(4, 1), torch.zeros(4)  # memory MSE of an epoch = its weight squared

    def states(*weights):
        return [{"weight": torch.tensor([[w]])} for w in weights]

    weights = states(0.0, 3.0, 1.0, 2.0, 1.0)  # memory MSE 0, 9, 1, 4, 1
    val = [1.0, 0.1, 0.5, 0.3, 0.5]
    assert _select_epoch(net, weights, val, x_mem, y_mem, math.inf) == 1  # no bound: the validation minimum
    assert _select_epoch(net, weights, val, x_mem, y_mem, 4.0) == 3  # epoch 1 breaks the bound
    assert _select_epoch(net, weights, val, x_mem, y_mem, 1.0) == 2  # 2 and 4 tie: the earlier
    assert _select_epoch(net, weights, val, x_mem, y_mem, 0.5) == 0  # none within the bound
    assert _select_epoch(net, weights, [0.1, 0.2, float("nan"), 0.3, 0.1], x_mem, y_mem, math.inf) == 0

    class Counting(torch.nn.Linear):  # counts the passes over the memory
        passes = 0

        def forward(self, x):
            Counting.passes += 1
            return super().forward(x)

    assert _select_epoch(Counting(1, 1, bias=False), weights, val, x_mem, y_mem, 4.0) == 3
    assert Counting.passes == 2  # epoch 1, then epoch 3; not the other three


def test_the_memory_bound_is_epoch_0_s_memory_mse_times_one_plus_rel_plus_abs(monkeypatch):
    """memory_tolerance = (rel, abs): the bound handed to the epoch selection is mse_0 (1 + rel) + abs, here
    4 x 1.1 + 1e-4 (the two read the other way round, 4 x 1.0001 + 0.1, would allow less)."""
    from llpl.learn import agem

    seen = []
    real = agem._select_epoch

    def spy(net, states, val_curve, x_mem, y_mem, limit):
        seen.append(limit)
        return real(net, states, val_curve, x_mem, y_mem, limit)

    monkeypatch.setattr(agem, "_select_epoch", spy)
    net = torch.nn.Linear(1, 1, bias=False).double()
    with torch.no_grad():
        net.weight.zero_()
    x = np.ones((4, 1))
    x_mem, y_mem = np.ones((2, 1)), np.full(2, 2.0)  # the memory's MSE at epoch 0: (0 - 2)^2 = 4
    agem_fit(net, x, np.ones(4), x_mem, y_mem, AgemConfig(epochs=1, lr=0.1), validation=(x, np.ones(4)),
             memory_tolerance=(0.1, 1e-4))  # fmt: skip
    assert seen == [pytest.approx(4.0 * 1.1 + 1e-4, rel=1e-12)]
