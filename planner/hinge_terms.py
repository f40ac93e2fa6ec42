"""The plan's hinge terms linearised by the planner itself, all at once, and handed to iSAM2 as linear factors.

GPMP2's nonlinear costs are hinges: the obstacle hinge of every (agent, interval) — its check points and body
spheres against the SDF — and the soft speed limit of every support state.  GTSAM calls a ``CustomFactor``'s
Python callback once per factor per evaluation, and inside ISAM2 every call copies the whole ``Values``
(see :mod:`planner.solve`): O(factors × states) per update.  Here every hinge of the team is evaluated in one
numpy pass at a given estimate (:meth:`HingeTerms.evaluate`), and a term whose linearisation is out of date —
new, on a changed part of the map, moved more than the relinearisation threshold since it was linearised, or
turning active — becomes a ``LinearContainerFactor`` holding its whitened Jacobian at
the new point (:meth:`HingeTerms.relinearise`): ``e(x) ≈ e(x̄) + J (x - x̄)``, i.e. ``A = J/σ`` and
``b = (J x̄ - e(x̄))/σ``.  A hinge inactive where it is linearised (zero error and gradient) has no factor; one
that turns inactive keeps its factor until its states move more than the threshold (hysteresis: dropping it
at once lets the GP prior pull the path straight back into the obstacle, an oscillation).  iSAM2 then only
re-eliminates the cliques above the factors that changed, and never calls back into Python for them.

Rows, Jacobians and whitening are those of :func:`planner.factors.obstacle.obstacle_error` and
:func:`planner.factors.velocity_limit.velocity_limit_error` (tests check the factors against them).
"""
from __future__ import annotations

import gtsam
import numpy as np

from .factors.base import unit_noise, zero_values
from .factors.obstacle import check_times, interpolate_positions

__all__ = ["HingeTerms", "Evaluation", "STICKY_BAND_M"]

STICKY_BAND_M = 0.02
"""[m] a hinge that had a factor keeps one while a body sphere is within this beyond ε (see relinearise)."""


class Evaluation:
    """Every hinge of the team at one estimate ``X`` (A, N1, D), whitened.

    Eager (every use needs them): ``e`` (A, N, T, S) / ``e_end`` (A, S) the obstacle hinges, ``ev`` (A, N1) the
    speed hinges, ``speed`` (A, N1) ‖v‖ and ``clear`` (A, N) the smallest body-sphere clearance over each
    interval's check points (the last interval also t_N) [m], < 0 inside an obstacle.  Made on first use from the
    field's lookup (a line-search trial that is rejected never needs them): ``G`` (A, N, T, S, 2) ∂e/∂p of every
    row at its check point, ``J_end`` (A, S, D), ``Jv`` (A, N1, D), and the factor rows ``eb`` / ``eb_end``:
    ``w (ε - d)`` unclipped for every sphere closer than ε + ``STICKY_BAND_M`` (else 0), whose Jacobians ``G``,
    ``J_end`` are (a hinge just beyond ε keeps pushing back).  :attr:`J0` / :attr:`J1` are made from ``G`` with
    the check coefficients ``coef`` (T, 4) only when asked for (the factors need a few rows).  An errors-only
    evaluation (``jac=False``) has none of the lazy ones (None) and no ``clear``.  An evaluation from ``k0`` on
    (:meth:`HingeTerms.evaluate`'s ``k_from``) reads free before it: zeros, infinite clearance."""

    __slots__ = ("X", "_e", "coef", "e_end", "clear", "ev", "speed", "_raw", "_k0", "_lazy", "_J", "_act")

    def __init__(self, X, e, coef, e_end, clear, ev, speed=None, raw=None, k0: int = 0):
        """``e``: the obstacle hinges of the intervals from ``k0`` on (the others read zero: :attr:`e` pads them)."""
        self.X, self._e, self.coef, self.e_end = X, e, coef, e_end
        self.clear, self.ev, self.speed = clear, ev, speed
        self._raw, self._k0 = raw, int(k0)
        """``raw``: (g, dist, dist_e, V, act, w, eps, w_vel, D, dim) of the lookup (g None: errors only)."""
        self._lazy: dict = {}
        self._J = self._act = None

    @property
    def e(self):
        return self._e if self._k0 <= 0 else self._get("e")

    G = property(lambda self: self._get("G"))
    J_end = property(lambda self: self._get("J_end"))
    Jv = property(lambda self: self._get("Jv"))
    eb = property(lambda self: self._get("eb"))
    eb_end = property(lambda self: self._get("eb_end"))
    banded = property(lambda self: self._get("banded"), doc="""(A, N) some factor row of the interval (the last one:
        also t_N) is not zero: a sphere closer than ε + ``STICKY_BAND_M`` (``eb`` / ``eb_end`` != 0 of the
        interval, without making them).""")

    def speed_rows(self, a: np.ndarray, k: np.ndarray) -> np.ndarray:
        """(n, D) :attr:`Jv` of the (agent, support) rows ``a``, ``k``, made for them alone."""
        raw, k0 = self._raw, self._k0
        if raw is None or raw[0] is None or raw[3] is None or (len(k) and int(k.min()) < k0):
            return self.Jv[a, k]
        _, _, _, V, act, _, _, w_vel, D, dim = raw
        return _speed_jacobian(V[a, k - k0], act[a, k - k0], self.speed[a, k], w_vel, D, dim)

    def rows(self, a, ks: np.ndarray, n_spheres: int) -> tuple:
        """``(G, eb)`` of agent ``a``'s intervals ``ks`` (``a`` an int, or one agent per interval) and its first
        ``n_spheres`` spheres: (len(ks), T, n, 2) and (len(ks), T, n) — :attr:`G` and :attr:`eb` of those rows, made
        for them alone."""
        raw, k0 = self._raw, self._k0
        if raw is None or raw[0] is None or (len(ks) and int(ks.min()) < k0):
            return (None if self.G is None else self.G[a, ks, :, :n_spheres]), self.eb[a, ks, :, :n_spheres]
        g, dist, _, _, _, w, eps, _, _, _ = raw
        A, N, T, S = dist.shape
        dr = dist[a, ks - k0, :, :n_spheres]
        return (_obstacle_gradient(g[:A * N * T * S].reshape(A, N, T, S, 2)[a, ks - k0, :, :n_spheres], dr, w, eps),
                _factor_rows(dr, w, eps))

    def _get(self, name: str):
        try:
            return self._lazy[name]
        except KeyError:
            v = self._lazy[name] = self._make(name)
            return v

    def _pad(self, a):
        """``a`` (A, n, ...) of the intervals / states from k0 on, as the whole horizon (zeros before)."""
        k0 = self._k0
        if a is None or k0 <= 0:
            return a
        return np.concatenate([np.zeros((a.shape[0], k0) + a.shape[2:], dtype=a.dtype), a], axis=1)

    def _make(self, name: str):
        if name == "e":
            return self._pad(self._e)
        if self._raw is None or self._raw[0] is None:
            return None
        g, dist, dist_e, V, act, w, eps, w_vel, D, dim = self._raw
        if name == "G":
            A, N, T, S = dist.shape
            return self._pad(_obstacle_gradient(g[:A * N * T * S].reshape(A, N, T, S, 2), dist, w, eps))
        if name == "J_end":
            A, S = dist_e.shape
            Je = np.zeros((A, S, D))
            Je[..., 0:2] = _obstacle_gradient(g[g.shape[0] - A * S:].reshape(A, S, 2), dist_e, w, eps)
            return Je
        if name == "eb":
            return self._pad(_factor_rows(dist, w, eps))
        if name == "eb_end":
            return _factor_rows(dist_e, w, eps)
        if name == "banded":  # w (ε - d) != 0 where d < band: d != ε
            band = eps + STICKY_BAND_M
            b = ((dist < band) & (dist != eps)).any(axis=(2, 3))
            b[:, -1] |= ((dist_e < band) & (dist_e != eps)).any(axis=1)
            return self._pad(b)
        if name == "Jv":
            if V is None:
                return None
            return self._pad(_speed_jacobian(V, act, self.speed[:, self._k0:], w_vel, D, dim))
        raise KeyError(name)

    @property
    def J0(self) -> np.ndarray:
        """(A, N, T, S, D) ∂e/∂x_k of every obstacle row."""
        return self._jacobians()[0]

    @property
    def J1(self) -> np.ndarray:
        """(A, N, T, S, D) ∂e/∂x_{k+1} of every obstacle row."""
        return self._jacobians()[1]

    def _jacobians(self):
        if self.G is None:  # an errors-only evaluation (jac=False)
            return None, None
        if self._J is None:
            self._J = interval_jacobians(self.G, self.coef, self.X.shape[-1])
        return self._J

    def obstacle_active(self) -> np.ndarray:
        """(A, N) any check point of the interval (the last one: also t_N) inside ε of an obstacle (made once per
        evaluation: read it, do not change it)."""
        if self._act is None:
            act = (self._e > 0).any(axis=(2, 3))
            act[:, -1] |= (self.e_end > 0).any(axis=1)
            self._act = self._pad(act)
        return self._act

    def cost(self, k_from: int = 0) -> float:
        """½ Σ of the squared whitened hinges of intervals / states from ``k_from`` on."""
        e = self._e[:, k_from - self._k0:] if k_from >= self._k0 else self.e[:, k_from:]
        c = float(np.sum(e ** 2)) + float(np.sum(self.e_end ** 2))
        if self.ev is not None:
            c += float(np.sum(self.ev[:, k_from:] ** 2))
        return 0.5 * c


def _obstacle_gradient(g: np.ndarray, dist: np.ndarray, w: float, eps: float) -> np.ndarray:
    """(..., 2) ∂e/∂p of the factor rows (whitened): the field's gradient ``g`` (..., 2) negated, for the spheres at
    clearance ``dist`` (...) within ε + ``STICKY_BAND_M`` (else 0)."""
    return g * (-w * (dist < eps + STICKY_BAND_M))[..., None]


def _factor_rows(dist: np.ndarray, w: float, eps: float) -> np.ndarray:
    """The factor rows ``w (ε - d)`` unclipped for the spheres at clearance ``dist`` within ε + ``STICKY_BAND_M``
    (else 0)."""
    return np.where(dist < eps + STICKY_BAND_M, w * (eps - dist), 0.0)


def _speed_jacobian(V: np.ndarray, act: np.ndarray, sp: np.ndarray, w_vel: float, D: int, dim: int) -> np.ndarray:
    """(..., D) ∂e/∂x of the speed hinges at velocities ``V`` (..., dim) with speeds ``sp``, active where ``act``."""
    J = np.zeros(V.shape[:-1] + (D,))
    J[..., dim:] = V * (w_vel * act / np.where(sp > 0, sp, 1.0))[..., None]
    return J


def interval_jacobians(G: np.ndarray, coef: np.ndarray, D: int) -> tuple:
    """``(J0, J1)`` (..., T, S, D) of obstacle rows whose ∂e/∂p at the check points is ``G`` (..., T, S, 2): a check
    point's position is ``c0 p_k + c1 v_k + c2 p_{k+1} + c3 v_{k+1}`` (``coef`` (T, 4))."""
    K = coef[:, None, :, None] * G[..., None, :]                          # (..., T, S, 4, 2): c_j ∂e/∂p
    if D == 4:  # planar: [p; v] is exactly [c0 G, c1 G] and [c2 G, c3 G]
        sh = G.shape[:-1] + (4,)
        return K[..., 0:2, :].reshape(sh), K[..., 2:4, :].reshape(sh)
    dim = D // 2
    J0 = np.zeros(G.shape[:-1] + (D,))
    J1 = np.zeros_like(J0)
    J0[..., 0:2], J0[..., dim:dim + 2] = K[..., 0, :], K[..., 1, :]
    J1[..., 0:2], J1[..., dim:dim + 2] = K[..., 2, :], K[..., 3, :]
    return J0, J1


class HingeTerms:
    """Bookkeeping of the linearised hinge factors of one iSAM2 graph (module docstring).

    ``layout``: the graph's :class:`planner.graph.Layout`; ``offsets (A, S, 2)`` / ``radii (A, S)`` /
    ``n_spheres (A,)``: the agents' body spheres (padded, :func:`planner.graph._spheres`); ``coef (T, 4)``: one
    interval's check coefficients; ``v_max (A,)`` [m/s] (inf = no limit); σ's as the planner's parameters.
    """

    def __init__(self, layout, offsets, radii, n_spheres, coef, *, eps: float, sigma_obs: float, v_max,
                 sigma_velocity: float, threshold: float):
        self.L = layout
        A, N1, D = layout.n_agents, layout.n_support, layout.D
        self.A, self.N, self.D, self.dim = A, N1 - 1, D, layout.dim
        self.off, self.rad, self.nS = offsets, radii, np.asarray(n_spheres, dtype=int)
        self.coef = np.asarray(coef, dtype=float)
        self.eps, self.w_obs, self.w_vel = float(eps), 1.0 / float(sigma_obs), 1.0 / float(sigma_velocity)
        vm = np.asarray(v_max, dtype=float).reshape(A)
        self.v_max = vm
        self.speed_agents = np.isfinite(vm)
        # (A, 1) the limits of the agents that have one (inf for the others), None when none has
        self._vm = np.where(self.speed_agents, vm, np.inf)[:, None] if self.speed_agents.any() else None
        self.threshold = float(threshold)
        # per obstacle term (a, k): factor index in iSAM2 (-1 none) and the two states it was linearised at, [x_k; x_k+1]
        self.o_idx = np.full((A, self.N), -1, dtype=np.int64)
        self.o_lin = np.full((A, self.N, 2 * D), np.nan)
        # per speed term (a, k)
        self.v_idx = np.full((A, N1), -1, dtype=np.int64)
        self.v_lin = np.full((A, N1, D), np.nan)
        self.v_sp0 = np.full((A, N1), np.nan)  # the speed ‖v‖ at v_lin
        self._masks: dict = {}  # _mask's, by (kind, k_from)
        self._zero_values = None  # gtsam.Values, made by _zero on first use
        self.relinearised = 0
        """Terms (re)linearised so far."""
        self.movers: tuple = ()
        """:class:`maps.moving.PredictedDisc` obstacles (space-time: each check point against the discs at its own
        time), on the clock of :attr:`t0`."""
        self.t0 = 0.0
        """[s] time of the graph's first support state on the movers' clock."""

    def set_movers(self, movers, t0: float) -> None:
        """Evaluate the hinges against ``movers`` too from now on (support k at ``t0 + k·dt``)."""
        self.movers, self.t0 = tuple(movers), float(t0)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, X: np.ndarray, sdf, *, jac: bool = True, k_from: int = 0, movers: bool = True) -> Evaluation:
        """All hinges at ``X`` (A, N1, D) against ``sdf``, whitened, with Jacobians and each interval's clearance
        (``jac=False``: errors only, for the line search's costs).  ``k_from``: only the intervals and states from
        it on are evaluated (the past of a replan: its terms are dropped); those before read as free (no error,
        infinite clearance), so a long plan's updates cost what its remaining horizon costs.  ``movers`` False:
        the field alone (not :attr:`movers`)."""
        k0 = int(k_from)
        if k0 <= 0:
            return self._evaluate(X, sdf, jac, 0, movers)
        if k0 >= X.shape[1] - 1:
            raise ValueError(f"k_from {k0} leaves no interval of {X.shape[1] - 1}")
        sub = self._evaluate(X[:, k0:], sdf, jac, k0, movers)

        def pad(a, fill=0.0):
            if a is None:
                return None
            out = np.full((a.shape[0], k0) + a.shape[2:], fill, dtype=a.dtype)
            return np.concatenate([out, a], axis=1)

        return Evaluation(X, sub._e, self.coef, sub.e_end, pad(sub.clear, np.inf), pad(sub.ev), pad(sub.speed),
                          raw=sub._raw, k0=k0)

    def _times(self, A: int, N: int, T: int, S: int, k0: int) -> np.ndarray:
        """Times of the sphere centres of :meth:`_evaluate` (intervals from ``k0``, then t_N), movers' clock."""
        dt = float(self.L.dt)
        tc = check_times(self.t0, dt, k0, N, T)                                                  # (N, T)
        return np.concatenate([np.broadcast_to(tc[None, :, :, None], (A, N, T, S)).reshape(-1),
                               np.full(A * S, self.t0 + (k0 + N) * dt)])

    def _evaluate(self, X: np.ndarray, sdf, jac: bool, k0: int = 0, movers: bool = True) -> Evaluation:
        dim, D, eps, w = self.dim, self.D, self.eps, self.w_obs
        P = interpolate_positions(X[:, :-1, None, :], X[:, 1:, None, :], self.coef)[..., :2]   # (A, N, T, 2)
        A, N, T = P.shape[:3]
        S = self.rad.shape[1]
        C = np.concatenate([(P[:, :, :, None, :] + self.off[:, None, None]).reshape(-1, 2),
                            (X[:, -1, None, :2] + self.off).reshape(-1, 2)])                  # spheres, then t_N
        if jac:
            d, g = sdf.distance_and_gradient(C)
        else:
            d, g = np.asarray(sdf.distance(C), dtype=float), None
        if movers and self.movers:
            from maps.moving import with_discs

            d, g = with_discs(d, g, C, self._times(A, N, T, S, k0), self.movers)
        n = A * N * T * S
        dist = d[:n].reshape(A, N, T, S) - self.rad[:, None, None]
        dist_e = d[n:].reshape(A, S) - self.rad
        e = w * np.maximum(eps - dist, 0.0)
        e_end = w * np.maximum(eps - dist_e, 0.0)
        ev = sp = V = act = None
        if self._vm is not None:
            V = X[..., dim:]
            sp = np.sqrt((V * V).sum(axis=-1))                                                   # (A, N1)
            act = sp > self._vm
            ev = self.w_vel * np.maximum(sp - self._vm, 0.0)
        if not jac:
            return Evaluation(X, e, self.coef, e_end, None, ev, speed=sp)
        clear = dist.min(axis=(2, 3))                                                            # (A, N)
        clear[:, -1] = np.minimum(clear[:, -1], dist_e.min(axis=1))
        return Evaluation(X, e, self.coef, e_end, clear, ev, speed=sp,
                          raw=(g, dist, dist_e, V, act, w, eps, self.w_vel, D, dim))

    # ------------------------------------------------------------------ factors
    def obstacle_blocks(self, ev: Evaluation, ak: np.ndarray):
        """Per agent of the (agent, interval) rows ``ak`` (row-major): ``(a, ks, J0, J1, b)`` — the linearised
        obstacle rows of its intervals ``ks`` at ``ev``, ``A = J`` on ``x_k`` and ``x_{k+1}`` (len(ks), T·S_a, D) each,
        ``b = J x̄ - e`` (len(ks), T·S_a), whitened.  The last interval's t_N rows are :meth:`end_block`'s."""
        D = self.D
        if len(ak) > 1 and (ak[1:, 0] < ak[:-1, 0]).any():                      # agent-major, as documented
            ak = ak[np.lexsort((ak[:, 1], ak[:, 0]))]
        cut = np.searchsorted(ak[:, 0], np.arange(self.A + 1))
        agents = np.flatnonzero(np.diff(cut))
        nS = self.nS[agents]
        if len(agents) > 1 and (nS == nS[0]).all():  # the same spheres count: every agent's rows in one pass
            a, k = ak[:, 0], ak[:, 1]
            G, E = ev.rows(a, k, int(nS[0]))
            J0, J1 = interval_jacobians(G, ev.coef, D)
            J0, J1 = J0.reshape(len(ak), -1, D), J1.reshape(len(ak), -1, D)
            B = (J0 @ ev.X[a, k, :, None])[..., 0] + (J1 @ ev.X[a, k + 1, :, None])[..., 0] - E.reshape(len(ak), -1)
            for a in agents.tolist():
                s = slice(int(cut[a]), int(cut[a + 1]))
                yield a, k[s], J0[s], J1[s], B[s]
            return
        for a in agents:
            a = int(a)
            ks = ak[cut[a]:cut[a + 1], 1]
            nS = int(self.nS[a])
            G, E = ev.rows(a, ks, nS)                                             # the rows asked for only
            E = E.reshape(len(ks), -1)
            J0, J1 = interval_jacobians(G, ev.coef, D)
            J0, J1 = J0.reshape(len(ks), -1, D), J1.reshape(len(ks), -1, D)
            B = (J0 @ ev.X[a, ks, :, None])[..., 0] + (J1 @ ev.X[a, ks + 1, :, None])[..., 0] - E
            yield a, ks, J0, J1, B

    def end_block(self, ev: Evaluation, a: int) -> tuple:
        """``(J, b)`` of agent ``a``'s t_N rows (its spheres at the last state, part of the last interval's term):
        ``J`` (S_a, D) on ``x_N``, ``b = J x̄_N - e`` (S_a,), whitened."""
        nS = int(self.nS[a])
        Je = ev.J_end[a, :nS]
        return Je, Je @ ev.X[a, -1] - ev.eb_end[a, :nS]

    def speed_blocks(self, ev: Evaluation, ak: np.ndarray) -> tuple:
        """``(J (n, D), b (n,))``: the linearised speed rows of the (agent, support) rows ``ak``, whitened."""
        a, k = ak[:, 0], ak[:, 1]
        J = ev.speed_rows(a, k)                                               # (n, D)
        return J, (J * ev.X[a, k]).sum(axis=1) - ev.ev[a, k]

    def _factors(self, ev: Evaluation, mk: np.ndarray, vk: np.ndarray | None) -> gtsam.NonlinearFactorGraph:
        """The linearised factors of the obstacle terms ``mk`` (agent, interval; row-major) and the speed terms ``vk``
        (agent, support) at ``ev``, in that order: one native ``JacobianFactor`` each (the last interval's holds
        its t_N rows too), wrapped by one C++ call (:func:`planner.factors.base.linear_graph`'s)."""
        gfg, N = gtsam.GaussianFactorGraph(), self.N
        for a, ks, J0, J1, B in self.obstacle_blocks(ev, mk):
            keys = self.L.keys[a].tolist()
            m = B.shape[1]
            for i, k in enumerate(ks.tolist()):
                if k == N - 1:  # the last interval also checks t_N (a function of x_{k+1} only)
                    Je, be = self.end_block(ev, a)
                    A0 = np.concatenate([J0[i], np.zeros_like(Je)])
                    A1 = np.concatenate([J1[i], Je])
                    b = np.concatenate([B[i], be])
                    gfg.add(gtsam.JacobianFactor(keys[k], A0, keys[k + 1], A1, b, unit_noise(len(b))))
                else:
                    gfg.add(gtsam.JacobianFactor(keys[k], J0[i], keys[k + 1], J1[i], B[i], unit_noise(m)))
        if vk is not None and len(vk):
            J, b = self.speed_blocks(ev, vk)
            unit = unit_noise(1)
            keys = self.L.keys[vk[:, 0], vk[:, 1]].tolist()
            for i, key in enumerate(keys):
                gfg.add(gtsam.JacobianFactor(key, J[i:i + 1], b[i:i + 1], unit))
        return gtsam.LinearContainerFactor.ConvertLinearGraph(gfg, self._zero())

    def _zero(self) -> gtsam.Values:
        """A zero linearisation point over every key of the layout (made once: the batch factors share it)."""
        if self._zero_values is None:
            self._zero_values = zero_values(self.L.keys.reshape(-1), self.D)
        return self._zero_values

    def fresh_at(self, ev: Evaluation, near: np.ndarray, *, k_from: int) -> int:
        """How many terms are active at ``ev`` without a factor (newly touching an obstacle or the speed limit), of
        those :meth:`relinearise` with these arguments would keep: a solution is not settled while there are such.
        Known before (and without) making the factors."""
        n = int((near & self._mask("obstacle", k_from) & ev.obstacle_active() & (self.o_idx < 0)).sum())
        if ev.ev is not None:
            n += int(((ev.ev > 0) & (self.v_idx < 0) & self._mask("speed_kept", k_from)).sum())
        return n

    def _mask(self, kind: str, k_from: int) -> np.ndarray:
        """The terms from ``k_from`` on, made once per (kind, k_from) (read them, do not change them): ``obstacle``
        (A, N) every agent's intervals, ``speed`` (A, N1) every agent's supports, ``speed_kept`` (A, N1) the
        supports of the agents with a speed limit (the speed terms kept in the graph)."""
        m = self._masks.get((kind, k_from))
        if m is None:
            m = np.zeros(self.o_idx.shape if kind == "obstacle" else self.v_idx.shape, dtype=bool)
            m[self.speed_agents if kind == "speed_kept" else slice(None), k_from:] = True
            if len(self._masks) >= 64:  # a long-lived graph sees many switches: keep the recent ones
                self._masks.clear()
            self._masks[(kind, k_from)] = m
        return m

    def relinearise(self, ev: Evaluation, near: np.ndarray, *, k_from: int, forced: np.ndarray | None = None,
                    drop_past: bool = True):
        """Bring the factors up to date at ``ev``: returns ``(new graph, tags, indices to remove, obstacle factors
        made)``.  ``near`` (A, N): obstacle terms that should be in the graph (within reach of the map);
        ``k_from``: terms before it are dropped (the past; ``drop_past`` False: they stay as they are — a replan's
        updates do not move the past, and removing its factors makes iSAM2 re-eliminate from there on: a later call
        with the default drops them); ``forced`` (A, N): relinearise these whatever they moved (the map changed
        under them).  The caller records the new factors' indices with :meth:`placed`."""
        X, thr = ev.X, self.threshold
        keep = near & self._mask("obstacle", k_from)
        have = self.o_idx >= 0
        act = ev.obstacle_active()
        XX = np.concatenate([X[:, :-1], X[:, 1:]], axis=2)              # (A, N, 2D): each interval's two states
        moved = np.abs(XX - self.o_lin).max(axis=2)                     # NaN (never linearised) stays NaN
        stale = ~(moved <= thr)                                         # NaN (never linearised) counts as stale
        # an active factor whose hinge went inactive keeps its linearisation until its states move on, and then
        # keeps a factor while a sphere is within STICKY_BAND_M beyond ε: dropping it at once lets the GP pull the
        # path straight back in (the hinge has no gradient beyond ε), an oscillation
        relin = keep & (stale | (act & ~have))
        sticky = have & ev.banded
        if forced is not None:
            relin |= keep & forced
        gone = ~keep if drop_past else ~keep & self._mask("obstacle", k_from)
        drop = have & (relin | gone)
        remove = self.o_idx[drop].tolist()
        self.o_idx[drop] = -1
        self.o_lin[relin] = XX[relin]
        mk = np.argwhere(relin & (act | sticky))                       # row-major: agent, then interval
        vk = None
        tags = [("obstacle", a, k) for a, k in mk.tolist()]
        made = len(mk)
        self.o_lin[gone] = np.nan
        if ev.ev is not None:
            sp_keep = self._mask("speed_kept", k_from)
            vhave = self.v_idx >= 0
            vact = ev.ev > 0
            # an active speed term is relinearised when its linearisation is off by more than a move of the
            # threshold across its direction would make it (‖v‖ − v̂₀·v ≤ thr² / 2‖v‖); a change of speed along v̂₀
            # (what the hinge asks for) is exact in the linear model and keeps it.  Any other term: moved > thr.
            vmoved = np.abs(X - self.v_lin).max(axis=2)
            dim = self.dim
            sp = ev.speed
            with np.errstate(invalid="ignore", divide="ignore"):
                off = sp - (X[..., dim:] * self.v_lin[..., dim:]).sum(axis=-1) / self.v_sp0  # ≥ 0; NaN: never
                bound = thr * thr / (2.0 * np.maximum(sp, thr))
            exact = vhave & vact & (off <= bound)
            vrel = sp_keep & ((~(vmoved <= thr) & ~exact) | (vact & ~vhave))
            vgone = ~sp_keep if drop_past else ~sp_keep & self._mask("speed", k_from)
            vdrop = vhave & (vrel | vgone)
            remove += self.v_idx[vdrop].tolist()
            self.v_idx[vdrop] = -1
            self.v_lin[vrel] = X[vrel]
            self.v_sp0[vrel] = sp[vrel]
            vk = np.argwhere(vrel & vact)
            tags += [("speed", a, k) for a, k in vk.tolist()]
            self.v_lin[vgone] = np.nan
            self.v_sp0[vgone] = np.nan
            self.relinearised += int(vrel.sum())
        self.relinearised += int(relin.sum())
        g = self._factors(ev, mk, vk) if tags else gtsam.NonlinearFactorGraph()
        return g, tags, remove, made

    def placed(self, tags, indices) -> None:
        """Record the iSAM2 factor indices of the factors :meth:`relinearise` made (same order)."""
        for (kind, a, k), i in zip(tags, indices):
            if kind == "obstacle":
                self.o_idx[a, k] = int(i)
            elif kind == "speed":
                self.v_idx[a, k] = int(i)
