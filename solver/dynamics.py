"""Batched discrete-time dynamics with closed-form derivatives.

Every model maps a batch of states ``x: (..., n)`` and controls ``u: (..., m)`` to next states
``x_next: (..., n)``. Besides ``step`` each model provides, in closed form and batched over all
leading dimensions,

- ``jacobians(x, u) -> (A, B)`` with ``A = df/dx: (..., n, n)`` and ``B = df/du: (..., n, m)``;
- ``contract_hessian(x, u, p) -> (..., n+m, n+m)``, the curvature ``sum_k p_k d^2 f_k / dw^2`` of
  the dynamics contracted with a costate ``p: (..., n)``, over ``w = (x, u)``.

The solver needs these second derivatives for the curvature of the shooting formulation; they
are written out by hand because generic nested autodiff over a rollout is orders of magnitude
slower (``solver/autodiff.py`` offers that path for new models: ``AutoDynamics``, 5-15x
slower in the solver, see ``docs/benchmarks.md``). The simulator in ``envs/`` uses the same
``step`` function, so there is one model of the world.

Bounds: ``state_lower/upper`` and ``control_lower/upper`` are tuples whose lengths must match
the dimensions (checked at construction); ``inf`` entries mean unbounded. The game turns finite
bounds into box constraints on x_1..x_T and u_0..u_{T-1}.
"""
from __future__ import annotations

import abc
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

Tensor = torch.Tensor


def _bounds(values: Sequence[float] | None, dim: int, name: str, default: float) -> tuple[float, ...]:
    if values is None:
        return (default,) * dim
    values = tuple(float(v) for v in values)
    if len(values) != dim:
        raise ValueError(f"{name} has {len(values)} entries but the dimension is {dim}")
    if any(math.isnan(v) for v in values):
        raise ValueError(f"{name} contains NaN: {values}")
    return values


def _placed(B: Tensor) -> Tensor:
    """``(..., T, n, m)`` -> ``(..., T, n, T m)``: ``B_t`` in column block ``t`` of row block ``t``."""
    *lead, T, n, m = B.shape
    eye = torch.eye(T, dtype=B.dtype, device=B.device)
    return (eye[:, None, :, None] * B[..., :, :, None, :]).reshape(*lead, T, n, T * m)


class Dynamics(abc.ABC):
    """Base class: a time-invariant discrete-time system x' = f(x, u) with box bounds."""

    state_dim: int
    control_dim: int
    is_linear: bool = False
    #: names of the state and control components, for documentation and rendering
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()

    def _init_bounds(self, state_lower, state_upper, control_lower, control_upper) -> None:
        n, m = self.state_dim, self.control_dim
        self.state_lower = _bounds(state_lower, n, "state_lower", -math.inf)
        self.state_upper = _bounds(state_upper, n, "state_upper", math.inf)
        self.control_lower = _bounds(control_lower, m, "control_lower", -math.inf)
        self.control_upper = _bounds(control_upper, m, "control_upper", math.inf)
        for lo, hi, name in (
            (self.state_lower, self.state_upper, "state"),
            (self.control_lower, self.control_upper, "control"),
        ):
            if any(a > b for a, b in zip(lo, hi)):
                raise ValueError(f"{name} lower bound exceeds upper bound: {lo} > {hi}")

    @abc.abstractmethod
    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """Next states ``(..., n)``."""

    @abc.abstractmethod
    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """``(A, B)``: ``df/dx (..., n, n)`` and ``df/du (..., n, m)``."""

    #: indices into ``w = (x, u)`` of the variables that enter ``f`` nonlinearly; the
    #: contracted Hessian is zero outside this block and is returned on it only
    hessian_support: tuple[int, ...] = ()

    def contract_hessian(self, x: Tensor, u: Tensor, p: Tensor) -> Tensor:
        """``sum_k p_k d^2 f_k/dw^2`` on ``hessian_support``: ``(..., h, h)``; empty if linear."""
        h = len(self.hessian_support)
        return x.new_zeros(x.shape[:-1] + (h, h))

    def clip_control(self, u: Tensor) -> Tensor:
        lo = u.new_tensor(self.control_lower)
        hi = u.new_tensor(self.control_upper)
        return torch.maximum(torch.minimum(u, hi), lo)

    def reachable(self, lo, hi, steps: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Bounds ``(lo, hi)`` of the states ``steps`` steps can reach from the box ``[lo, hi]``
        under any admissible control (the state bounds held, as the simulation holds them). By
        default the state bounds where finite and the box itself where not: a model that knows
        its rates (the bicycle, the double integrator) says more: the default is the state bounds
        (infinite where the model has none)."""
        return tuple(self.state_lower), tuple(self.state_upper)

    def integrator_rows(self) -> tuple[tuple[int, int, float], ...]:
        """``(i, j, b)`` for each state component ``i`` with a finite bound whose next value is
        affine in one control ``j`` with the constant coefficient ``b`` (``x'_i = g(x) + b u_j``,
        e.g. a speed driven by an acceleration): the components ``limit_control`` keeps within
        their bounds. None by default (a model without them is only clipped to its control box)."""
        return ()

    def limit_control(self, x: Tensor, u: Tensor, tol: float = 1e-6) -> tuple[Tensor, Tensor]:
        """``u (..., m)`` clipped to the control box and limited so that the next state respects
        the state bounds of ``integrator_rows``, and a mask ``(...)`` of the controls changed.

        Only violations larger than ``tol`` (in state units) are acted on: equilibrium plans
        meet their bounds to the solver's tolerance, and are applied unchanged. A bounded
        component that its control box cannot bring back within bounds gets the box's nearest
        control."""
        boxed = self.clip_control(u)
        changed = (boxed != u).any(-1)
        rows = self.integrator_rows()
        if not rows:
            return boxed, changed
        x1 = self.step(x, boxed)
        out = boxed.clone()
        for i, j, b in rows:
            lo, hi = self.state_lower[i], self.state_upper[i]
            xi = x1[..., i]
            fix = torch.where(xi > hi + tol, (hi - xi) / b, torch.where(xi < lo - tol, (lo - xi) / b, torch.zeros_like(xi)))
            moved = fix != 0
            out[..., j] = torch.where(moved, out[..., j] + fix, out[..., j])
            changed = changed | moved
        return self.clip_control(out), changed

    def rollout(self, x0: Tensor, us: Tensor) -> Tensor:
        """States ``(..., T+1, n)`` from ``x0: (..., n)`` under controls ``us: (..., T, m)``."""
        xs = [x0]
        for t in range(us.shape[-2]):
            xs.append(self.step(xs[-1], us[..., t, :]))
        return torch.stack(xs, dim=-2)

    def _key(self) -> tuple:
        """Hashable description: equal keys mean interchangeable models (batched together)."""
        return (type(self).__name__, self.state_dim, self.control_dim)

    #: If ``df/dx`` has a unit diagonal and is triangular in this order of the state components
    #: (``x'_i`` depends on ``x_j``, ``j != i``, only for ``j`` earlier in the order), the
    #: sensitivities and costates are cumulative sums, one component at a time, instead of
    #: loops over time. ``None``: generic loops.
    triangular_order: tuple[int, ...] | None = None

    def sensitivities(self, A: Tensor, B: Tensor) -> Tensor:
        """``S_{t+1} = dx_{t+1} / du`` for ``t = 0..T-1``: ``(..., T, n, T m)`` from the stage
        Jacobians ``A: (..., T, n, n)``, ``B: (..., T, n, m)``, by ``S_{t+1} = A_t S_t + B_t E_t``
        (``E_t`` selects ``u_t``; ``S_0 = 0``)."""
        *lead, T, n, m = B.shape
        if self.triangular_order is not None:
            # S_{t+1}[i] = sum_{s<=t} B_s[i] E_s + sum_{s<t} sum_j A_s[i, j] S_s[j]  (j earlier in the order)
            tril = torch.tril(torch.ones(T, T, dtype=B.dtype, device=B.device))[:, :, None]  # (t, s, 1)
            inplace = not torch.is_grad_enabled()
            out = B.new_empty(*lead, T, n, T * m) if inplace else None
            rows: list[Tensor | None] = [None] * n
            for k, i in enumerate(self.triangular_order):
                direct = (tril * B[..., None, :, i, :]).reshape(*lead, T, T * m)  # (..., t, s m)
                coupled = self.triangular_order[:k]
                if coupled:
                    c = sum(A[..., 1:, i, j, None] * rows[j][..., :-1, :] for j in coupled)  # stages 1..T-1
                    c = torch.cumsum(c, -2)
                    direct = torch.cat((direct[..., :1, :], direct[..., 1:, :] + c), -2)
                if inplace:
                    out[..., :, i, :] = direct
                    rows[i] = out[..., :, i, :]
                else:
                    rows[i] = direct
            return out if inplace else torch.stack(rows, -2)  # type: ignore[arg-type]
        placed = _placed(B)  # B_t E_t: (..., T, n, T m)
        Ss = [placed[..., 0, :, :]]
        for t in range(1, T):
            Ss.append(placed[..., t, :, :] + A[..., t, :, :] @ Ss[-1])
        return torch.stack(Ss, -3)

    def costates(self, A: Tensor, g: Tensor) -> Tensor:
        """Costates ``p_t`` of ``x_{t+1}``, ``t = 0..T-1``: ``(..., T, n)``, from the stage
        Jacobians ``A: (..., T, n, n)`` and the direct gradients ``g: (..., T, n)`` by
        ``p_{T-1} = g_{T-1}``, ``p_t = g_t + A_{t+1}^T p_{t+1}``."""
        T, n = g.shape[-2], g.shape[-1]
        if self.triangular_order is not None:
            cols: list[Tensor | None] = [None] * n
            order = self.triangular_order[::-1]
            for jn, j in enumerate(order):
                inc = g[..., :, j]
                for i in order[:jn]:  # components that depend on x_j
                    coupling = A[..., 1:, i, j] * cols[i][..., 1:]
                    inc = inc + torch.cat((coupling, torch.zeros_like(inc[..., :1])), -1)
                cols[j] = torch.flip(torch.cumsum(torch.flip(inc, (-1,)), -1), (-1,))
            return torch.stack(cols, -1)  # type: ignore[arg-type]
        P = torch.empty_like(g)
        P[..., T - 1, :] = g[..., T - 1, :]
        AT = A.transpose(-1, -2)
        for t in range(T - 2, -1, -1):
            P[..., t, :] = g[..., t, :] + (AT[..., t + 1, :, :] @ P[..., t + 1, :, None]).squeeze(-1)
        return P


class KinematicBicycle(Dynamics):
    """Kinematic bicycle with the "reverse Euler" update of the reference implementation.

    State ``(px, py, v, th)``: position [scaled length units], longitudinal speed [units/s] and
    heading [rad]; control ``(a, phi)``: acceleration [units/s^2] and steering angle [rad].
    With wheelbase ``l`` and step ``dt``::

        v'  = v + a dt
        th' = th + (v / l) tan(phi) dt       (uses the speed before the update)
        px' = px + cos(th') v' dt            (uses the updated heading and speed)
        py' = py + sin(th') v' dt
    """

    state_dim = 4
    control_dim = 2
    state_names = ("px", "py", "v", "th")
    control_names = ("a", "phi")

    def __init__(
        self,
        dt: float = 0.1,
        wheelbase: float = 0.1,
        state_lower=None,
        state_upper=None,
        control_lower=None,
        control_upper=None,
    ) -> None:
        if dt <= 0 or wheelbase <= 0:
            raise ValueError(f"dt and wheelbase must be positive, got dt={dt}, wheelbase={wheelbase}")
        self.dt = float(dt)
        self.wheelbase = float(wheelbase)
        self._init_bounds(state_lower, state_upper, control_lower, control_upper)

    def _key(self) -> tuple:
        return super()._key() + (self.dt, self.wheelbase)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        px, py, v, th = x.unbind(-1)
        a, phi = u.unbind(-1)
        dt, l = self.dt, self.wheelbase
        v1 = v + a * dt
        th1 = th + (v / l) * torch.tan(phi) * dt
        return torch.stack((px + torch.cos(th1) * v1 * dt, py + torch.sin(th1) * v1 * dt, v1, th1), -1)

    def reachable(self, lo, hi, steps: int):
        """Speed within its bounds; position within ``steps dt`` times the largest speed; heading
        within ``steps dt`` times the largest turn rate ``v_max tan(phi_max) / l``."""
        lo, hi = list(lo), list(hi)
        vlo, vhi = max(self.state_lower[2], lo[2] - abs(self.control_lower[0]) * self.dt * steps), \
            min(self.state_upper[2], hi[2] + abs(self.control_upper[0]) * self.dt * steps)
        vmax = max(abs(vlo), abs(vhi))
        phi = min(max(abs(self.control_lower[1]), abs(self.control_upper[1])), math.pi / 2 - 1e-3)
        d, turn = vmax * self.dt * steps, vmax * math.tan(phi) / self.wheelbase * self.dt * steps
        return (lo[0] - d, lo[1] - d, vlo, lo[3] - turn), (hi[0] + d, hi[1] + d, vhi, hi[3] + turn)

    def integrator_rows(self):
        """The speed: ``v' = v + a dt`` (where ``v`` is bounded)."""
        return ((2, 0, self.dt),) if math.isfinite(self.state_lower[2]) or math.isfinite(self.state_upper[2]) else ()

    #: (v, th, a, phi): px and py enter the update linearly
    hessian_support = (2, 3, 4, 5)
    #: v' needs v; th' needs th, v; px', py' need themselves, v, th
    triangular_order = (2, 3, 0, 1)

    def rollout(self, x0: Tensor, us: Tensor) -> Tensor:
        """All states at once: each update uses only quantities computed before it (speed, then
        heading from the pre-update speed, then position from the new speed and heading), so
        the trajectory is a chain of cumulative sums rather than a loop over time."""
        dt, l = self.dt, self.wheelbase
        px0, py0, v0, th0 = (x0[..., i : i + 1] for i in range(4))
        a, phi = us[..., 0], us[..., 1]
        v = torch.cat((v0, v0 + dt * torch.cumsum(a, -1)), -1)  # v_0 .. v_T
        th = torch.cat((th0, th0 + (dt / l) * torch.cumsum(v[..., :-1] * torch.tan(phi), -1)), -1)
        step = dt * v[..., 1:]
        px = torch.cat((px0, px0 + torch.cumsum(torch.cos(th[..., 1:]) * step, -1)), -1)
        py = torch.cat((py0, py0 + torch.cumsum(torch.sin(th[..., 1:]) * step, -1)), -1)
        return torch.stack((px, py, v, th), -1)

    def _parts(self, x: Tensor, u: Tensor):
        """Speed and heading updates and their gradients over ``w = (px, py, v, th, a, phi)``."""
        v, th = x[..., 2], x[..., 3]
        a, phi = u.unbind(-1)
        dt, l = self.dt, self.wheelbase
        k = torch.tan(phi)
        sec2 = 1.0 + k * k
        v1 = v + a * dt
        th1 = th + (v / l) * k * dt
        z, o = torch.zeros_like(v), torch.ones_like(v)
        gth = torch.stack((z, z, dt / l * k, o, z, dt / l * v * sec2), -1)
        gv = torch.stack((z, z, o, z, dt * o, z), -1)
        return v, k, sec2, v1, torch.cos(th1), torch.sin(th1), gth, gv

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        _, _, _, v1, c, s, gth, gv = self._parts(x, u)
        dt = self.dt
        gpx = dt * (c[..., None] * gv - (v1 * s)[..., None] * gth)
        gpy = dt * (s[..., None] * gv + (v1 * c)[..., None] * gth)
        gpx[..., 0] += 1.0
        gpy[..., 1] += 1.0
        J = torch.stack((gpx, gpy, gv, gth), -2)  # rows px', py', v', th'
        return J[..., :4], J[..., 4:]

    def contract_hessian(self, x: Tensor, u: Tensor, p: Tensor) -> Tensor:
        v, k, sec2, v1, c, s, gth, gv = self._parts(x, u)
        dt, l = self.dt, self.wheelbase
        sup = list(self.hessian_support)
        gth, gv = gth[..., sup], gv[..., sup]  # over (v, th, a, phi)
        # Hessian of th' = th + dt/l v tan(phi): d2/dv dphi = dt/l sec2, d2/dphi2 = 2 dt/l v tan sec2
        hth = x.new_zeros(x.shape[:-1] + (4, 4))
        hth[..., 0, 3] = hth[..., 3, 0] = dt / l * sec2
        hth[..., 3, 3] = dt / l * v * 2.0 * k * sec2
        outer_vt = gv[..., :, None] * gth[..., None, :]
        sym_vt = outer_vt + outer_vt.transpose(-1, -2)
        outer_tt = gth[..., :, None] * gth[..., None, :]
        # px' = px + dt v' cos th',  py' = py + dt v' sin th'
        ppx, ppy, pth = p[..., 0], p[..., 1], p[..., 3]
        a_ = (dt * (c * ppy - s * ppx))[..., None, None]  # weight of sym(gv, gth)
        b_ = (-dt * v1 * (c * ppx + s * ppy))[..., None, None]  # weight of gth gth'
        h_ = (dt * v1 * (c * ppy - s * ppx) + pth)[..., None, None]  # weight of hess(th')
        return a_ * sym_vt + b_ * outer_tt + h_ * hth


class LinearDynamics(Dynamics):
    """Time-invariant linear system ``x' = A x + B u``."""

    is_linear = True

    def __init__(self, A, B, state_lower=None, state_upper=None, control_lower=None, control_upper=None):
        A = torch.as_tensor(A, dtype=torch.float64)
        B = torch.as_tensor(B, dtype=torch.float64)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (n, n), got shape {tuple(A.shape)}")
        if B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"B must be (n, m) with n = {A.shape[0]}, got shape {tuple(B.shape)}")
        self.A, self.B = A, B
        self.state_dim, self.control_dim = A.shape[0], B.shape[1]
        self._init_bounds(state_lower, state_upper, control_lower, control_upper)

    def _key(self) -> tuple:
        return super()._key() + (tuple(self.A.flatten().tolist()), tuple(self.B.flatten().tolist()))

    def _mats(self, x: Tensor):
        return self.A.to(dtype=x.dtype, device=x.device), self.B.to(dtype=x.dtype, device=x.device)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        A, B = self._mats(x)
        return x @ A.T + u @ B.T

    def rollout(self, x0: Tensor, us: Tensor) -> Tensor:
        """``x_t = A^t x0 + sum_s A^{t-1-s} B u_s`` for all t in a few batched products."""
        A, B = self._mats(x0)
        T = us.shape[-2]
        powers = [torch.eye(self.state_dim, dtype=A.dtype, device=A.device)]
        for _ in range(T):
            powers.append(A @ powers[-1])
        P = torch.stack(powers)  # (T+1, n, n)
        free = torch.einsum("tij,...j->...ti", P, x0)
        # forced response: x_{t+1} gets sum_{s<=t} A^{t-s} B u_s
        Bu = us @ B.T  # (..., T, n)
        idx = torch.arange(T, device=A.device)
        lag = (idx[:, None] - idx[None, :]).clamp(min=0)  # (t, s)
        G = P[lag] * (idx[:, None] >= idx[None, :])[..., None, None].to(A.dtype)  # (T, T, n, n)
        forced = torch.einsum("tsij,...sj->...ti", G, Bu)
        return torch.cat((free[..., :1, :], free[..., 1:, :] + forced), -2)

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        A, B = self._mats(x)
        shape = x.shape[:-1]
        return A.expand(shape + A.shape), B.expand(shape + B.shape)

    def integrator_rows(self):
        """Each bounded state component driven by one control (one nonzero entry in its row of ``B``)."""
        rows = []
        for i in range(self.state_dim):
            if not (math.isfinite(self.state_lower[i]) or math.isfinite(self.state_upper[i])):
                continue
            nz = torch.nonzero(self.B[i]).flatten().tolist()
            if len(nz) == 1:
                rows.append((i, nz[0], float(self.B[i, nz[0]])))
        return tuple(rows)


class DoubleIntegrator(LinearDynamics):
    """Double integrator in ``dim`` (1 or 2) spatial dimensions, exact zero-order-hold update.

    State ``(p, v)`` for ``dim = 1`` and ``(px, py, vx, vy)`` for ``dim = 2`` [m, m/s];
    control: acceleration [m/s^2] per axis. ``p' = p + v dt + a dt^2 / 2``, ``v' = v + a dt``.
    """

    def __init__(self, dim: int = 1, dt: float = 0.1, **bounds):
        if dim not in (1, 2):
            raise ValueError(f"dim must be 1 or 2, got {dim}")
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        eye = torch.eye(dim, dtype=torch.float64)
        zero = torch.zeros(dim, dim, dtype=torch.float64)
        A = torch.cat((torch.cat((eye, dt * eye), 1), torch.cat((zero, eye), 1)), 0)
        B = torch.cat((0.5 * dt * dt * eye, dt * eye), 0)
        self.dim, self.dt = dim, float(dt)
        super().__init__(A, B, **bounds)
        self.triangular_order = tuple(range(dim, 2 * dim)) + tuple(range(dim))  # velocities, then positions
        self.state_names = ("p", "v") if dim == 1 else ("px", "py", "vx", "vy")
        self.control_names = ("a",) if dim == 1 else ("ax", "ay")

    def reachable(self, lo, hi, steps: int):
        """Velocity within its bounds; position moved by at most the extreme velocity plus half the
        largest acceleration's ``dt`` per step."""
        k, dt = self.dim, self.dt
        lo, hi = list(lo), list(hi)
        out_lo, out_hi = list(lo), list(hi)
        for j in range(k):
            amax = max(abs(self.control_lower[j]), abs(self.control_upper[j]))
            vlo = max(self.state_lower[k + j], lo[k + j] - amax * dt * steps)
            vhi = min(self.state_upper[k + j], hi[k + j] + amax * dt * steps)
            out_lo[k + j], out_hi[k + j] = vlo, vhi
            out_lo[j] = lo[j] + (min(vlo, 0.0) - 0.5 * amax * dt) * dt * steps
            out_hi[j] = hi[j] + (max(vhi, 0.0) + 0.5 * amax * dt) * dt * steps
        return tuple(out_lo), tuple(out_hi)


@dataclass(frozen=True)
class ProductDynamics:
    """Joint dynamics of independent subsystems; joint state and control are concatenations.

    ``step(x, u)`` with ``x: (..., sum n_i)`` and ``u: (..., sum m_i)``. The solver uses the
    subsystems directly; this joint view is what simulators step.
    """

    subsystems: tuple[Dynamics, ...]
    state_offsets: tuple[int, ...] = field(init=False)
    control_offsets: tuple[int, ...] = field(init=False)

    def __post_init__(self):
        if not self.subsystems:
            raise ValueError("ProductDynamics needs at least one subsystem")
        so, co = [0], [0]
        for d in self.subsystems:
            so.append(so[-1] + d.state_dim)
            co.append(co[-1] + d.control_dim)
        object.__setattr__(self, "state_offsets", tuple(so))
        object.__setattr__(self, "control_offsets", tuple(co))

    @property
    def state_dim(self) -> int:
        return self.state_offsets[-1]

    @property
    def control_dim(self) -> int:
        return self.control_offsets[-1]

    def split_state(self, x: Tensor) -> list[Tensor]:
        o = self.state_offsets
        return [x[..., o[i] : o[i + 1]] for i in range(len(self.subsystems))]

    def split_control(self, u: Tensor) -> list[Tensor]:
        o = self.control_offsets
        return [u[..., o[i] : o[i + 1]] for i in range(len(self.subsystems))]

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        if x.shape[-1] != self.state_dim or u.shape[-1] != self.control_dim:
            raise ValueError(
                f"expected state (..., {self.state_dim}) and control (..., {self.control_dim}), "
                f"got {tuple(x.shape)} and {tuple(u.shape)}"
            )
        parts = [d.step(xi, ui) for d, xi, ui in zip(self.subsystems, self.split_state(x), self.split_control(u))]
        return torch.cat(parts, -1)

    def clip_control(self, u: Tensor) -> Tensor:
        parts = [d.clip_control(ui) for d, ui in zip(self.subsystems, self.split_control(u))]
        return torch.cat(parts, -1)
