"""Change of frame, world → robot ("Abs2Rel"): a world point seen from a robot's own frame.

In the search and pressure-plate graphs each ground robot keeps robot-local estimates of the
targets, plates, door and goal; an Abs2Rel connection ties such a relative estimate to the
absolute (world-frame) estimate of the same point and to the robot's pose.
"""

from __future__ import annotations

import torch

from wtfg.interconnection import Interconnection

_RELATIVE = object()  # default ``updates``: the relative estimate only


def _check_width(what: str, value: torch.Tensor, dim: int) -> None:
    if value.ndim != 2 or value.shape[1] != dim:
        raise ValueError(f"{what}: expected shape (B, {dim}), got {tuple(value.shape)}")


def _infer_heading(name: str, heading: bool | None, width: int) -> bool:
    if heading is None:
        if width not in (2, 3):
            raise ValueError(
                f"'{name}': the robot input has {width} components; give heading=True (x, y, θ first) "
                "or heading=False (x, y first)"
            )
        return width == 3
    if width < (3 if heading else 2):
        raise ValueError(f"'{name}': the robot input has {width} components, too few for heading={heading}")
    return bool(heading)


class Abs2Rel2D(Interconnection):
    """``h = x_rel - R(θ)ᵀ (p_world - p_robot)``: a world point in a planar robot's frame.

    ``R(θ) = [[cos θ, -sin θ], [sin θ, cos θ]]`` is the robot's heading (robot → world), so a
    point straight ahead of a robot heading ``θ = +90°`` appears at ``+x`` in its frame. With
    ``v = R(θ)ᵀ d``, ``d = p_world - p_robot``, the Jacobians are

    * ``∂h/∂x_rel = I``, ``∂h/∂p_world = -R(θ)ᵀ``, ``∂h/∂p_robot = +R(θ)ᵀ``,
    * ``∂h/∂θ = [-v_y, v_x]ᵀ`` (zero columns for any further robot components).

    Args:
        name: interconnection name.
        relative: estimator of the point in the robot's frame ``(B, 2)``.
        robot: estimator of the robot pose ``(x, y)`` or ``(x, y, θ)`` (``θ`` its third
            component; further components, e.g. velocities, are ignored).
        world_point: estimator (or sensor) of the point in the world frame ``(B, 2)``.
        heading: whether the robot input carries ``θ`` as its third component. ``None``: a
            2-component robot has no rotation, a 3-component one has ``θ``; other widths need it.
        updates: default ``(relative,)``: the frame change feeds the relative estimate only;
            pass ``None`` (every estimator) or any other tuple to override.
        noise, robust: as :class:`wtfg.interconnection.Interconnection` (default exact).

    Residual dimension 2. Input order: ``(relative, robot, world_point)``.
    """

    def __init__(self, name: str, relative: str, robot: str, world_point: str, *,
                 heading: bool | None = None, updates=_RELATIVE, **kw):
        super().__init__(name, (relative, robot, world_point), 2,
                         updates=(relative,) if updates is _RELATIVE else updates, **kw)
        self.heading = heading

    def _split(self, rel, robot, world):
        _check_width(f"'{self.name}' relative", rel, 2)
        _check_width(f"'{self.name}' world_point", world, 2)
        heading = _infer_heading(self.name, self.heading, robot.shape[1])
        d = world - robot[:, :2]
        if not heading:
            return heading, d, None, None
        th = robot[:, 2]
        return heading, d, torch.cos(th), torch.sin(th)

    def residual(self, rel, robot, world):
        heading, d, c, s = self._split(rel, robot, world)
        if not heading:
            return rel - d
        v = torch.stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]), dim=1)
        return rel - v

    def jacobians(self, rel, robot, world):
        heading, d, c, s = self._split(rel, robot, world)
        B, nr = robot.shape
        eye = torch.eye(2, dtype=rel.dtype).expand(B, 2, 2)
        if not heading:
            Rt = eye
            J_th = None
        else:
            Rt = torch.stack((torch.stack((c, s), dim=1), torch.stack((-s, c), dim=1)), dim=1)  # R(θ)ᵀ
            vx = c * d[:, 0] + s * d[:, 1]
            vy = -s * d[:, 0] + c * d[:, 1]
            J_th = torch.stack((-vy, vx), dim=1).unsqueeze(2)
        cols = [Rt]
        if J_th is not None:
            cols.append(J_th)
        used = 2 + (J_th is not None)
        if nr > used:
            cols.append(torch.zeros(B, 2, nr - used, dtype=rel.dtype))
        J_robot = torch.cat(cols, dim=2) if len(cols) > 1 else Rt
        return eye, J_robot, -Rt


def _hat(w: torch.Tensor) -> torch.Tensor:
    """``(B, 3) -> (B, 3, 3)`` skew-symmetric matrices, ``hat(w) v = w × v``."""
    z = torch.zeros_like(w[:, 0])
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    return torch.stack((
        torch.stack((z, -wz, wy), dim=1),
        torch.stack((wz, z, -wx), dim=1),
        torch.stack((-wy, wx, z), dim=1),
    ), dim=1)


def so3_exp(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation matrix and left Jacobian of a batch of rotation vectors (axis-angle).

    ``R = I + a [w]× + b [w]×²`` and ``J_l = I + b [w]× + c [w]×²`` with ``a = sin θ/θ``,
    ``b = (1 - cos θ)/θ²``, ``c = (θ - sin θ)/θ³``, ``θ = ‖w‖`` (Taylor series below
    ``θ = 0.01``, so both stay smooth and differentiable at ``w = 0``). Same convention as
    ``gtsam.Rot3.Expmap``: ``R(w + δ) ≈ Exp(J_l(w) δ) R(w)``.

    Args:
        w: ``(B, 3)``.

    Returns:
        ``R`` and ``J_l``, each ``(B, 3, 3)``.
    """
    t2 = (w * w).sum(dim=1)
    small = t2 < 1e-4
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    st, ct = torch.sin(t), torch.cos(t)
    a = torch.where(small, 1 - t2 / 6 + t2**2 / 120 - t2**3 / 5040, st / t)
    b = torch.where(small, 0.5 - t2 / 24 + t2**2 / 720 - t2**3 / 40320, (1 - ct) / t2s)
    c = torch.where(small, 1.0 / 6 - t2 / 120 + t2**2 / 5040 - t2**3 / 362880, (t - st) / (t2s * t))
    K = _hat(w)
    K2 = K @ K
    eye = torch.eye(3, dtype=w.dtype).expand(w.shape[0], 3, 3)
    R = eye + a[:, None, None] * K + b[:, None, None] * K2
    Jl = eye + b[:, None, None] * K + c[:, None, None] * K2
    return R, Jl


class Abs2Rel3D(Interconnection):
    """``h = x_rel - R(ω)ᵀ (p_world - p_robot)``: a world point in a robot's 3-D frame.

    ``R(ω) = Exp(ω)`` (robot → world) from the rotation vector ``ω`` held by the estimator
    ``robot_rotation``; without one, ``R = I`` (a robot that does not rotate, or whose
    rotation is irrelevant). With ``d = p_world - p_robot``:

    * ``∂h/∂x_rel = I``, ``∂h/∂p_world = -Rᵀ``, ``∂h/∂p_robot = +Rᵀ``,
    * ``∂h/∂ω = -Rᵀ [d]× J_l(ω)`` (``J_l`` the left Jacobian of SO(3), see :func:`so3_exp`).

    Args:
        name: interconnection name.
        relative: estimator of the point in the robot's frame ``(B, 3)``.
        robot_position: estimator of the robot's position ``(B, 3)``.
        world_point: estimator (or sensor) of the point in the world frame ``(B, 3)``.
        robot_rotation: optional estimator of the robot's orientation as a rotation vector
            (axis-angle) ``(B, 3)``; ``None`` for identity.
        updates: default ``(relative,)``; pass ``None`` (every estimator) or a tuple to override.
        noise, robust: as :class:`wtfg.interconnection.Interconnection` (default exact).

    Residual dimension 3. Input order: ``(relative, robot_position, world_point[, robot_rotation])``.
    """

    def __init__(self, name: str, relative: str, robot_position: str, world_point: str, *,
                 robot_rotation: str | None = None, updates=_RELATIVE, **kw):
        inputs = (relative, robot_position, world_point) + (() if robot_rotation is None else (robot_rotation,))
        super().__init__(name, inputs, 3, updates=(relative,) if updates is _RELATIVE else updates, **kw)
        self.rotated = robot_rotation is not None

    def _parts(self, values):
        if len(values) != len(self.inputs):
            raise ValueError(
                f"'{self.name}': expected {len(self.inputs)} inputs {list(self.inputs)}, got {len(values)}"
            )
        for n, v in zip(self.inputs, values):
            _check_width(f"'{self.name}' input '{n}'", v, 3)
        rel, pos, world = values[:3]
        return rel, world - pos, (values[3] if self.rotated else None)

    def residual(self, *values):
        rel, d, w = self._parts(values)
        if w is None:
            return rel - d
        R, _ = so3_exp(w)
        return rel - (R.transpose(1, 2) @ d.unsqueeze(2)).squeeze(2)

    def jacobians(self, *values):
        rel, d, w = self._parts(values)
        B = rel.shape[0]
        eye = torch.eye(3, dtype=rel.dtype).expand(B, 3, 3)
        if w is None:
            return eye, eye, -eye
        R, Jl = so3_exp(w)
        Rt = R.transpose(1, 2)
        return eye, Rt, -Rt, -(Rt @ _hat(d) @ Jl)
