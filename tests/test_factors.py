"""The interconnection library: Jacobians three ways (autograd, finite differences, GTSAM) and behaviour."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np
import pytest
import torch
from wtfg.factors import (
    Abs2Rel2D,
    Abs2Rel3D,
    BeaconRange,
    BeamRange,
    BiasedMeasurement,
    DirectMeasurement,
    Displacement,
    Distance,
    LikelihoodFromDistance,
    PlanarOdometry,
    RangeBearing2D,
    SwitchedCoupling,
    Velocity,
)

from wtfg import RecursiveEstimator, Static
from wtfg.estimation import _unary_error
from wtfg.interconnection import Interconnection, autograd_jacobians

DT = torch.float64
B = 4
SEEDS = (0, 1, 2)


# ----------------------------------------------------------------------------- the cases

def _normal(g, *shape, scale=1.0):
    return scale * torch.randn(*shape, generator=g, dtype=DT)


def _uniform(g, lo, hi, *shape):
    return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=DT)


def _away(g, a, lo=0.5, hi=2.0):
    """A point at distance in [lo, hi] from each row of ``a`` (away from the singular point)."""
    u = _normal(g, *a.shape)
    u = u / u.norm(dim=1, keepdim=True)
    return a + _uniform(g, lo, hi, a.shape[0], 1) * u


def _rotvec(g, lo, hi):
    u = _normal(g, B, 3)
    return u / u.norm(dim=1, keepdim=True) * _uniform(g, lo, hi, B, 1)


def _range_bearing_inputs(g, heading):
    t = _normal(g, B, 2)
    r = _away(g, t)
    if heading:
        r = torch.cat((r, _uniform(g, -3.0, 3.0, B, 1)), dim=1)
    d = t - r[:, :2]
    rho = d.norm(dim=1)
    phi = torch.atan2(d[:, 1], d[:, 0]) - (r[:, 2] if heading else 0.0)
    # measurement near the truth, so the wrapped bearing residual stays away from its jump at ±π
    z = torch.stack((rho + _normal(g, B, scale=0.1), phi + _uniform(g, -1.0, 1.0, B)), dim=1)
    return [t, r, z]


@dataclass(frozen=True)
class Case:
    id: str
    make: object  # () -> Interconnection | ProcessModel
    sample: object  # (generator) -> list of (B, n_k) inputs

    def build(self):
        obj = self.make()
        if isinstance(obj, Interconnection):
            return obj, obj.residual, obj.jacobians
        return obj, obj.predict, obj.jacobians


CASES = [
    Case("DirectMeasurement-full", lambda: DirectMeasurement("dm", "x", "z", 3),
         lambda g: [_normal(g, B, 3), _normal(g, B, 3)]),
    Case("DirectMeasurement-indices", lambda: DirectMeasurement("dm", "x", "z", indices=(0, 2)),
         lambda g: [_normal(g, B, 4), _normal(g, B, 2)]),
    Case("Velocity", lambda: Velocity("u", 0.1), lambda g: [_normal(g, B, 2), _normal(g, B, 2)]),
    Case("Velocity-gain", lambda: Velocity("u", 0.1, gain=[[1.0, 0.5], [0.0, -1.0], [2.0, 0.0]]),
         lambda g: [_normal(g, B, 3), _normal(g, B, 2)]),
    Case("Displacement", lambda: Displacement("u"), lambda g: [_normal(g, B, 3), _normal(g, B, 3)]),
    Case("Abs2Rel2D-no-heading", lambda: Abs2Rel2D("a2r", "rel", "robot", "world"),
         lambda g: [_normal(g, B, 2), _normal(g, B, 2), _normal(g, B, 2)]),
    Case("Abs2Rel2D-heading", lambda: Abs2Rel2D("a2r", "rel", "robot", "world"),
         lambda g: [_normal(g, B, 2), torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1)), 1), _normal(g, B, 2)]),
    Case("Abs2Rel2D-heading-extra-components", lambda: Abs2Rel2D("a2r", "rel", "robot", "world", heading=True),
         lambda g: [_normal(g, B, 2), _normal(g, B, 5), _normal(g, B, 2)]),
    Case("Abs2Rel3D-identity", lambda: Abs2Rel3D("a2r", "rel", "pos", "world"),
         lambda g: [_normal(g, B, 3), _normal(g, B, 3), _normal(g, B, 3)]),
    Case("Abs2Rel3D-rotation", lambda: Abs2Rel3D("a2r", "rel", "pos", "world", robot_rotation="rot"),
         lambda g: [_normal(g, B, 3), _normal(g, B, 3), _normal(g, B, 3), _rotvec(g, 0.3, 2.8)]),
    Case("Abs2Rel3D-small-rotation", lambda: Abs2Rel3D("a2r", "rel", "pos", "world", robot_rotation="rot"),
         lambda g: [_normal(g, B, 3), _normal(g, B, 3), _normal(g, B, 3), _rotvec(g, 1e-4, 5e-3)]),
    Case("Distance-2D", lambda: Distance("dist", "d", "a", "b"),
         lambda g: (lambda a: [_uniform(g, 0, 2, B, 1), a, _away(g, a)])(_normal(g, B, 2))),
    Case("Distance-3D", lambda: Distance("dist", "d", "a", "b"),
         lambda g: (lambda a: [_uniform(g, 0, 2, B, 1), a, _away(g, a)])(_normal(g, B, 3))),
    Case("RangeBearing2D-no-heading", lambda: RangeBearing2D("rb", "t", "r", "z"),
         lambda g: _range_bearing_inputs(g, False)),
    Case("RangeBearing2D-heading", lambda: RangeBearing2D("rb", "t", "r", "z"),
         lambda g: _range_bearing_inputs(g, True)),
    Case("SwitchedCoupling", lambda: SwitchedCoupling("sc", "obj", "ee", "grasp", dim=3),
         lambda g: [_normal(g, B, 3), _normal(g, B, 3), _uniform(g, 0.1, 0.9, B, 1)]),
    Case("SwitchedCoupling-offset", lambda: SwitchedCoupling("sc", "obj", "ee", "grasp", offset=[0.0, 0.0, -0.1]),
         lambda g: [_normal(g, B, 3), _normal(g, B, 3), _uniform(g, 0.1, 0.9, B, 1)]),
    Case("LikelihoodFromDistance-below",
         lambda: LikelihoodFromDistance("lk", "p", "d", scale=0.05, threshold=0.2),
         lambda g: [_uniform(g, 0, 1, B, 1), _uniform(g, 0.05, 0.35, B, 1)]),
    Case("LikelihoodFromDistance-above",
         lambda: LikelihoodFromDistance("lk", "p", "d", scale=0.3, threshold=1.0, direction="above"),
         lambda g: [_uniform(g, 0, 1, B, 1), _uniform(g, 0.0, 2.0, B, 1)]),
    Case("PlanarOdometry", lambda: PlanarOdometry("odo"),
         lambda g: [torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1)), 1),
                    torch.cat((_uniform(g, 0, 1, B, 1), _uniform(g, -0.5, 0.5, B, 1)), 1)]),
    Case("PlanarOdometry-heading-drift", lambda: PlanarOdometry("odo", heading_drift=True),
         lambda g: [torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1), _uniform(g, -0.05, 0.05, B, 1)), 1),
                    torch.cat((_uniform(g, 0, 1, B, 1), _uniform(g, -0.5, 0.5, B, 1)), 1)]),
    Case("BiasedMeasurement-world", lambda: BiasedMeasurement("bm", "x", "b", "z", 2),
         lambda g: [_normal(g, B, 2), 0.05 * _normal(g, B, 2), _normal(g, B, 2)]),
    Case("BiasedMeasurement-bearing", lambda: BiasedMeasurement("bm", "x", "b", "z", 2, frame="bearing"),
         lambda g: [_away(g, torch.zeros(B, 2)), 0.05 * _normal(g, B, 2), _normal(g, B, 2)]),
    Case("BeamRange", lambda: BeamRange("beam", "x", "z", 0.3),
         lambda g: (lambda z: [z + 0.05 * _normal(g, B, 2), z])(_away(g, torch.zeros(B, 2)))),
    Case("BiasedMeasurement-reading-offset",
         lambda: BiasedMeasurement("bm", "x", "b", "z", 2, frame="reading", offset=[0.03, -0.01]),
         lambda g: [_normal(g, B, 2), 0.05 * _normal(g, B, 2), _away(g, torch.zeros(B, 2))]),
    Case("BiasedMeasurement-bearing-offset",
         lambda: BiasedMeasurement("bm", "x", "b", "z", 2, frame="bearing", offset=[0.03, -0.01]),
         lambda g: [_away(g, torch.zeros(B, 2)), 0.05 * _normal(g, B, 2), _normal(g, B, 2)]),
    Case("BeaconRange-known", lambda: BeaconRange("br", "pose", "r", position=[1.0, -2.0]),
         lambda g: [torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1)), 1), _uniform(g, 1, 4, B, 1)]),
    Case("BeaconRange-estimated-bias", lambda: BeaconRange("br", "pose", "r", beacon="b", bias="beta"),
         lambda g: (lambda p: [p, _uniform(g, 1, 4, B, 1), _away(g, p[:, :2]), _normal(g, B, 1)])(
             torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1)), 1))),
    Case("BeaconRange-known-bias", lambda: BeaconRange("br", "pose", "r", position=[0.5, 0.5], bias="beta"),
         lambda g: [_normal(g, B, 2), _uniform(g, 1, 4, B, 1), _normal(g, B, 1)]),
    Case("BeaconRange-known-gain", lambda: BeaconRange("br", "pose", "r", position=[1.0, -2.0], gain=1.07),
         lambda g: [torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1)), 1), _uniform(g, 1, 4, B, 1)]),
    Case("BeaconRange-estimated-scale", lambda: BeaconRange("br", "pose", "r", position=[0.5, 0.5], scale="k"),
         lambda g: [torch.cat((_normal(g, B, 2), _uniform(g, -3, 3, B, 1)), 1), _uniform(g, 1, 4, B, 1),
                    _uniform(g, 0.9, 1.1, B, 1)]),
    Case("BeaconRange-scale-and-bias", lambda: BeaconRange("br", "pose", "r", beacon="b", scale="k", bias="beta"),
         lambda g: (lambda p: [p, _uniform(g, 1, 4, B, 1), _away(g, p), _uniform(g, 0.9, 1.1, B, 1),
                               _normal(g, B, 1)])(_normal(g, B, 2))),
]
IC_CASES = [c for c in CASES if isinstance(c.make(), Interconnection)]


def _inputs(case, seed):
    return case.sample(torch.Generator().manual_seed(1000 * seed + 7))


def _central_differences(fn, values, k, h=1e-6):
    cols = []
    for j in range(values[k].shape[1]):
        e = torch.zeros_like(values[k])
        e[:, j] = h
        plus = list(values)
        minus = list(values)
        plus[k] = values[k] + e
        minus[k] = values[k] - e
        cols.append((fn(*plus) - fn(*minus)) / (2 * h))
    return torch.stack(cols, dim=2)


def _bound_error(fn, jac, slot, values, row, this, v, H):
    """``fn`` of one input (the GTSAM variable), the others bound: like ``wtfg.estimation._unary_error``."""
    args = [x[row:row + 1] for x in values]
    args[slot] = torch.from_numpy(v.atVector(this.keys()[0])).unsqueeze(0)
    with torch.no_grad():
        if H is not None:
            H[0] = jac(*args)[slot][0].numpy()
        return fn(*args)[0].numpy()


def _gtsam_linearization(error, x: np.ndarray, m: int):
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), [0], error)
    values = gtsam.Values()
    values.insert(0, x)
    return factor.linearize(values).jacobian()


# ----------------------------------------------------------------------------- Jacobians, three ways

@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_analytic_jacobians_match_autograd(case, seed):
    _, fn, jac = case.build()
    values = _inputs(case, seed)
    analytic = jac(*values)
    auto = autograd_jacobians(fn, values, fn(*values).shape[1])
    assert len(analytic) == len(values)
    for J, Ja, x in zip(analytic, auto, values):
        assert J.shape == Ja.shape == (B, Ja.shape[1], x.shape[1])
        torch.testing.assert_close(J, Ja, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_analytic_jacobians_match_central_differences(case, seed):
    _, fn, jac = case.build()
    values = _inputs(case, seed)
    for k, J in enumerate(jac(*values)):
        torch.testing.assert_close(J, _central_differences(fn, values, k), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_analytic_jacobians_match_gtsam_linearization(case, seed):
    obj, fn, jac = case.build()
    values = _inputs(case, seed)
    with torch.no_grad():
        r_all, J_all = fn(*values), jac(*values)
    m = r_all.shape[1]
    for row in range(B):
        for slot, x in enumerate(values):
            x0 = x[row].numpy().copy()
            A, b = _gtsam_linearization(partial(_bound_error, fn, jac, slot, values, row), x0, m)
            np.testing.assert_allclose(A, J_all[slot][row].numpy(), atol=1e-12)
            np.testing.assert_allclose(b, -r_all[row].numpy(), atol=1e-12)
            if isinstance(obj, Interconnection):  # the production adapter, too
                bound = [v[row:row + 1] for v in values]
                A2, b2 = _gtsam_linearization(partial(_unary_error, obj, slot, bound), x0, m)
                np.testing.assert_allclose(A2, A, atol=1e-12)
                np.testing.assert_allclose(b2, b, atol=1e-12)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_analytic_jacobians_are_differentiable_like_autograd(case):
    """The torch twin differentiates through ``jacobians``: its gradients must be autograd's."""
    _, fn, jac = case.build()
    values = [v.requires_grad_(True) for v in _inputs(case, 0)]
    g = torch.Generator().manual_seed(3)
    analytic = jac(*values)
    weights = [torch.randn(J.shape, generator=g, dtype=DT) for J in analytic]

    def grads(jacs):
        loss = sum((w * J).sum() for w, J in zip(weights, jacs))
        if not loss.requires_grad:
            return [torch.zeros_like(v) for v in values]
        out = torch.autograd.grad(loss, values, allow_unused=True)
        return [torch.zeros_like(v) if o is None else o for v, o in zip(values, out)]

    for ga, gb in zip(grads(analytic), grads(autograd_jacobians(fn, values, analytic[0].shape[1]))):
        torch.testing.assert_close(ga, gb, atol=1e-8, rtol=1e-8)


@pytest.mark.parametrize("case", IC_CASES, ids=lambda c: c.id)
def test_residual_jacobians_and_noise_are_finite_on_zero_inputs(case):
    """The graph builder's dimension check evaluates every interconnection on zero inputs."""
    ic = case.make()
    zeros = [torch.zeros(1, v.shape[1], dtype=DT) for v in _inputs(case, 0)]
    r, jac, R = ic.residual(*zeros), ic.jacobians(*zeros), ic.noise_cov(*zeros)
    assert r.shape == (1, ic.dim) and torch.isfinite(r).all()
    for J, z in zip(jac, zeros):
        assert J.shape == (1, ic.dim, z.shape[1]) and torch.isfinite(J).all()
    assert R.shape[-2:] == (ic.dim, ic.dim) and torch.isfinite(R).all()


@pytest.mark.parametrize("case", IC_CASES, ids=lambda c: c.id)
def test_noise_is_symmetric_positive_semidefinite_per_row(case):
    ic = case.make()
    values = _inputs(case, 1)
    R = ic.noise_cov(*values)
    if R.ndim == 2:
        R = R.expand(B, *R.shape)
    assert R.shape == (B, ic.dim, ic.dim)
    torch.testing.assert_close(R, R.transpose(1, 2))
    assert torch.linalg.eigvalsh(R).min() >= -1e-12


# ----------------------------------------------------------------------------- frames

def _rot2(theta):
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]], dtype=DT)


def test_abs2rel2d_residual_is_zero_for_consistent_configuration_without_heading():
    ic = Abs2Rel2D("a2r", "rel", "robot", "world")
    robot = torch.tensor([[1.0, -2.0]], dtype=DT)
    rel = torch.tensor([[0.3, 0.7]], dtype=DT)
    world = robot + rel
    torch.testing.assert_close(ic.residual(rel, robot, world), torch.zeros(1, 2, dtype=DT), atol=1e-15, rtol=0)
    assert ic.residual(rel + 0.1, robot, world).abs().max() > 0.09


def test_abs2rel2d_residual_is_zero_for_consistent_configuration_with_heading():
    ic = Abs2Rel2D("a2r", "rel", "robot", "world")
    theta = 2.3
    pos = torch.tensor([0.5, 1.5], dtype=DT)
    rel = torch.tensor([1.2, -0.4], dtype=DT)
    world = pos + _rot2(theta) @ rel  # the robot frame placed in the world
    robot = torch.cat((pos, torch.tensor([theta], dtype=DT))).unsqueeze(0)
    r = ic.residual(rel.unsqueeze(0), robot, world.unsqueeze(0))
    torch.testing.assert_close(r, torch.zeros(1, 2, dtype=DT), atol=1e-14, rtol=0)


def test_abs2rel2d_point_ahead_of_robot_heading_plus_90_degrees_is_at_plus_x():
    ic = Abs2Rel2D("a2r", "rel", "robot", "world")
    robot = torch.tensor([[2.0, 3.0, math.pi / 2]], dtype=DT)
    world = torch.tensor([[2.0, 4.0]], dtype=DT)  # one metre along world +y, where the robot faces
    ahead = torch.tensor([[1.0, 0.0]], dtype=DT)
    torch.testing.assert_close(ic.residual(ahead, robot, world), torch.zeros(1, 2, dtype=DT), atol=1e-15, rtol=0)
    rel = -ic.residual(torch.zeros(1, 2, dtype=DT), robot, world)  # R(θ)ᵀ (p_world - p_robot)
    assert rel[0, 0] > 0.99 and abs(rel[0, 1]) < 1e-12


def test_abs2rel2d_needs_heading_flag_for_ambiguous_robot_width():
    ic = Abs2Rel2D("a2r", "rel", "robot", "world")
    with pytest.raises(ValueError, match="heading"):
        ic.residual(torch.zeros(1, 2, dtype=DT), torch.zeros(1, 4, dtype=DT), torch.zeros(1, 2, dtype=DT))


def test_abs2rel3d_residual_is_zero_for_consistent_configuration_with_gtsam_rotation():
    ic = Abs2Rel3D("a2r", "rel", "pos", "world", robot_rotation="rot")
    w = np.array([0.4, -1.1, 0.7])
    R = gtsam.Rot3.Expmap(w).matrix()
    pos, rel = np.array([1.0, 2.0, -0.5]), np.array([0.3, -0.2, 0.9])
    world = pos + R @ rel
    t = [torch.from_numpy(a).unsqueeze(0) for a in (rel, pos, world, w)]
    torch.testing.assert_close(ic.residual(*t), torch.zeros(1, 3, dtype=DT), atol=1e-14, rtol=0)


def test_abs2rel3d_without_rotation_is_a_plain_offset_and_updates_relative_only():
    ic = Abs2Rel3D("a2r", "rel", "pos", "world")
    assert ic.inputs == ("rel", "pos", "world") and ic.updates == ("rel",)
    pos, world = torch.tensor([[1.0, 2.0, 3.0]], dtype=DT), torch.tensor([[1.5, 1.0, 3.25]], dtype=DT)
    torch.testing.assert_close(ic.residual(world - pos, pos, world), torch.zeros(1, 3, dtype=DT))
    assert Abs2Rel3D("a2r", "rel", "pos", "world", updates=None).updates is None
    assert Abs2Rel2D("a2r", "rel", "robot", "world", updates=("rel", "robot")).updates == ("rel", "robot")


def test_abs2rel3d_point_ahead_of_robot_yawed_plus_90_degrees_is_at_plus_x():
    ic = Abs2Rel3D("a2r", "rel", "pos", "world", robot_rotation="rot")
    yaw = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=DT)
    zero = torch.zeros(1, 3, dtype=DT)
    world = torch.tensor([[0.0, 2.0, 0.0]], dtype=DT)
    rel = -ic.residual(zero, zero, world, yaw)
    torch.testing.assert_close(rel, torch.tensor([[2.0, 0.0, 0.0]], dtype=DT), atol=1e-14, rtol=0)


# ----------------------------------------------------------------------------- distances

def test_distance_residual_is_zero_at_the_true_distance_and_finite_where_points_coincide():
    ic = Distance("dist", "d", "a", "b")
    a, b = torch.tensor([[0.0, 0.0, 0.0]], dtype=DT), torch.tensor([[3.0, 4.0, 0.0]], dtype=DT)
    torch.testing.assert_close(ic.residual(torch.tensor([[5.0]], dtype=DT), a, b), torch.zeros(1, 1, dtype=DT))
    J = ic.jacobians(torch.zeros(1, 1, dtype=DT), a, a)
    assert all(torch.isfinite(j).all() for j in J)
    assert abs(ic.residual(torch.zeros(1, 1, dtype=DT), a, a).item()) <= ic.eps


def test_range_bearing_residual_is_zero_for_a_consistent_measurement_with_heading():
    ic = RangeBearing2D("rb", "t", "r", "z")
    robot = torch.tensor([[1.0, 1.0, math.pi / 2]], dtype=DT)
    target = torch.tensor([[1.0, 3.0]], dtype=DT)  # straight ahead, 2 m away: bearing 0
    r = ic.residual(target, robot, torch.tensor([[2.0, 0.0]], dtype=DT))
    torch.testing.assert_close(r, torch.zeros(1, 2, dtype=DT), atol=1e-12, rtol=0)


def test_range_bearing_wraps_the_bearing_residual_across_plus_minus_pi():
    ic = RangeBearing2D("rb", "t", "r", "z")
    robot = torch.zeros(1, 2, dtype=DT)
    target = torch.tensor([[-1.0, -0.01]], dtype=DT)  # bearing just above -π
    phi = math.atan2(-0.01, -1.0)
    z = torch.tensor([[math.hypot(1.0, 0.01), math.pi - 0.01]], dtype=DT)  # measured just below +π
    r = ic.residual(target, robot, z)
    expected = (math.pi - 0.01) - phi - 2 * math.pi
    assert abs(r[0, 1].item() - expected) < 1e-12 and abs(expected) < 0.03


def test_range_bearing_residual_always_lies_in_minus_pi_to_pi():
    ic = RangeBearing2D("rb", "t", "r", "z")
    g = torch.Generator().manual_seed(5)
    n = 200
    t, r = _normal(g, n, 2), torch.cat((_normal(g, n, 2), _uniform(g, -20, 20, n, 1)), 1)
    z = torch.cat((_uniform(g, 0, 3, n, 1), _uniform(g, -20, 20, n, 1)), 1)
    b = ic.residual(t, r, z)[:, 1]
    assert (b > -math.pi).all() and (b <= math.pi).all()
    # the wrapped residual differs from the unwrapped one by whole turns
    raw = z[:, 1] - torch.atan2(t[:, 1] - r[:, 1], t[:, 0] - r[:, 0]) + r[:, 2]
    turns = (raw - b) / (2 * math.pi)
    torch.testing.assert_close(turns, turns.round(), atol=1e-9, rtol=0)


# ----------------------------------------------------------------------------- switching

def test_switched_coupling_noise_shrinks_as_the_likelihood_rises():
    ic = SwitchedCoupling("sc", "obj", "ee", "grasp", noise=[1e-4, 2e-4, 3e-4])
    p = torch.tensor([[0.0], [0.05], [0.5], [0.9], [1.0]], dtype=DT)
    x = torch.zeros(5, 3, dtype=DT)
    R = ic.noise_cov(x, x, p)
    tr = torch.diagonal(R, dim1=1, dim2=2).sum(1)
    assert (tr[1:] < tr[:-1]).all()
    torch.testing.assert_close(R[-1], torch.diag(torch.tensor([1e-4, 2e-4, 3e-4], dtype=DT)))
    torch.testing.assert_close(R[0], R[-1] / ic.floor)  # decoupled: capped at R / floor


def test_switched_coupling_residual_ignores_the_likelihood_and_subtracts_the_offset():
    ic = SwitchedCoupling("sc", "obj", "ee", "grasp", offset=[0.0, 0.0, -0.1])
    assert ic.updates == ("obj",)
    ee = torch.tensor([[0.2, 0.3, 0.5]], dtype=DT)
    obj = ee + torch.tensor([[0.0, 0.0, -0.1]], dtype=DT)
    for p in (0.0, 0.3, 1.0):
        r = ic.residual(obj, ee, torch.tensor([[p]], dtype=DT))
        torch.testing.assert_close(r, torch.zeros(1, 3, dtype=DT))


def test_switched_coupling_noise_is_differentiable_in_the_likelihood():
    ic = SwitchedCoupling("sc", "obj", "ee", "grasp", dim=2, noise=1e-2)
    p = torch.tensor([[0.4]], dtype=DT, requires_grad=True)
    x = torch.zeros(1, 2, dtype=DT)
    (grad,) = torch.autograd.grad(ic.noise_cov(x, x, p)[0, 0, 0], p)
    torch.testing.assert_close(grad, torch.tensor([[-1e-2 / 0.4**2]], dtype=DT))


def test_switched_coupling_needs_a_dimension():
    with pytest.raises(ValueError, match="dim"):
        SwitchedCoupling("sc", "obj", "ee", "grasp")


# ----------------------------------------------------------------------------- likelihood

@pytest.mark.parametrize("direction", ["below", "above"])
def test_likelihood_from_distance_is_one_half_at_the_threshold(direction):
    ic = LikelihoodFromDistance("lk", "p", "d", scale=0.1, threshold=0.4, direction=direction)
    r = ic.residual(torch.tensor([[0.5]], dtype=DT), torch.tensor([[0.4]], dtype=DT))
    torch.testing.assert_close(r, torch.zeros(1, 1, dtype=DT))
    assert ic.updates == ("p",)


@pytest.mark.parametrize("direction, sign", [("below", -1), ("above", 1)])
def test_likelihood_from_distance_is_monotone_in_the_distance(direction, sign):
    ic = LikelihoodFromDistance("lk", "p", "d", scale=0.1, threshold=0.4, direction=direction)
    d = torch.linspace(0.0, 1.0, 51, dtype=DT).unsqueeze(1)
    p = ic.probability(d)[:, 0]
    steps = torch.diff(p)
    assert (sign * steps > 0).all()
    assert (p > 0).all() and (p < 1).all()
    if direction == "below":
        assert p[0] > 0.95 and p[-1] < 0.01


def test_likelihood_from_distance_rejects_unknown_direction():
    with pytest.raises(ValueError, match="direction"):
        LikelihoodFromDistance("lk", "p", "d", scale=0.1, threshold=0.4, direction="near")


# ----------------------------------------------------------------------------- native GTSAM factors

def _linearize_at(factor, points: dict[int, np.ndarray]):
    values = gtsam.Values()
    for key, x in points.items():
        values.insert(key, x)
    return factor.linearize(values).jacobian()


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("case", IC_CASES, ids=lambda c: c.id)
def test_native_gtsam_factor_equals_the_custom_factor(case, seed):
    """Where a factor offers a built-in GTSAM equivalent, it linearises exactly like its residual."""
    obj = case.make()
    values = _inputs(case, seed)
    noise = gtsam.noiseModel.Unit.Create(obj.dim)
    offered = 0
    for slot, x in enumerate(values):
        bound = [v[:1] for v in values]
        native = obj.gtsam_factor(0, slot, bound, noise)
        if native is None:
            continue
        offered += 1
        x0 = x[0].numpy().copy() + 0.1  # away from the bound value
        A, b = _linearize_at(native, {0: x0})
        A2, b2 = _gtsam_linearization(partial(_unary_error, obj, slot, bound), x0, obj.dim)
        np.testing.assert_allclose(A, A2, atol=1e-12)
        np.testing.assert_allclose(b, b2, atol=1e-12)
    if type(obj).__name__ == "DirectMeasurement" and obj.indices is None:
        assert offered == 1  # the full-state direct measurement is native on its state


@pytest.mark.parametrize("process", [Velocity("u", 0.05), Velocity("u", 0.1, gain=-2.0), Static()],
                         ids=["velocity", "velocity-gain", "static"])
def test_native_process_factor_equals_the_custom_process_factor(process):
    from wtfg.estimation import _process_error

    spec = RecursiveEstimator("x", 2, ([0.0, 0.0], [1.0, 1.0]), process, process_noise=1.0)
    g = torch.Generator().manual_seed(3)
    u = [torch.randn(1, 2, generator=g, dtype=torch.float64)] if process.controls else []
    noise = gtsam.noiseModel.Unit.Create(2)
    native = process.gtsam_factor(0, 1, u, noise)
    assert native is not None
    custom = gtsam.CustomFactor(noise, [0, 1], partial(_process_error, spec, u))
    points = {0: np.array([0.3, -0.7]), 1: np.array([1.1, 0.4])}
    A, b = _linearize_at(native, points)
    A2, b2 = _linearize_at(custom, points)
    np.testing.assert_allclose(A, A2, atol=1e-12)
    np.testing.assert_allclose(b, b2, atol=1e-12)


@pytest.mark.parametrize("case", IC_CASES, ids=lambda c: c.id)
def test_linearize_agrees_with_residual_and_jacobians(case):
    obj = case.make()
    values = _inputs(case, 0)
    r, jac = obj.linearize(*values)
    torch.testing.assert_close(r, obj.residual(*values), atol=0, rtol=0)
    for J, J2 in zip(jac, obj.jacobians(*values)):
        torch.testing.assert_close(J, J2, atol=0, rtol=0)


def test_input_support_folds_only_the_columns_a_factor_reads():
    """A factor on a block of a large sensor (the search map's bands) declares the block (``input_support``): its
    Jacobian is zero elsewhere, and the fold over the block equals the fold over the whole sensor, for a diagonal
    and a full covariance, with an exact (zero-noise) input skipped."""
    from wtfg.factors import MaskedGridObservation

    from wtfg.interconnection import folded_noise

    g = torch.Generator().manual_seed(3)
    n, k, start = 12, 5, 4
    ic = MaskedGridObservation("grid", "o", "seen", "values", k, start=start)
    o = _uniform(g, 0, 1, B, k)
    m = (torch.rand(B, n, generator=g) < 0.6).to(DT)
    z = (torch.rand(B, n, generator=g) < 0.5).to(DT)
    a = _normal(g, n, n)
    full = a @ a.T + torch.eye(n, dtype=DT)
    diag = torch.diag(_uniform(g, 0.01, 0.1, n))
    auto = autograd_jacobians(ic.residual, (o, m, z), k)
    outside = torch.ones(n, dtype=torch.bool)
    outside[ic.input_support(1)] = False
    for J in auto[1:]:
        assert J[..., outside].abs().max() == 0 and J[..., ~outside].abs().max() > 0
    for C in (diag, full):
        covs = (None, torch.zeros(n, n, dtype=DT), C)
        want = ic.noise_cov(o, m, z) + auto[1] @ covs[1] @ auto[1].mT + auto[2] @ C @ auto[2].mT
        got = folded_noise(ic, 0, (o, m, z), covs, batched=True)
        torch.testing.assert_close(got, 0.5 * (want + want.mT), atol=1e-14, rtol=0)
