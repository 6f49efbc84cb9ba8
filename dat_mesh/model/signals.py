"""Reference signals phi_i(t), harmonic exosystem disturbances and FDIA signals.

Everything here is a pure, vectorised function of time: the simulator evaluates a whole chunk
of rounds at once, the agent process evaluates one instant, the injector process evaluates the
targets it serves. All share these functions, so a lock-step networked run sees bit-identical
values to the reference simulator.

References (eq. 48 and Section V-C) are sums of sinusoids and polynomials per agent and per
dimension, stored densely: ``amp, omega, phase`` of shape (N, p, M) and polynomial
coefficients (ascending powers) of shape (N, p, D+1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dat_mesh.errors import DatMeshError
from dat_mesh.model import kernels


@dataclass(frozen=True)
class ReferenceBank:
    """phi_i(t) = sum_m amp sin(omega t + phase) + sum_k c_k t^k, per agent and dimension."""

    amp: np.ndarray  # (N, p, M)
    omega: np.ndarray  # (N, p, M)
    phase: np.ndarray  # (N, p, M)
    poly: np.ndarray  # (N, p, D+1), ascending powers

    @property
    def n(self) -> int:
        return int(self.amp.shape[0])

    @property
    def dim(self) -> int:
        return int(self.amp.shape[1])

    def subset(self, idx: np.ndarray | list[int]) -> ReferenceBank:
        """The bank of the agents ``idx`` (0-based), e.g. one agent inside its own process."""
        idx = np.asarray(idx)
        return ReferenceBank(self.amp[idx], self.omega[idx], self.phase[idx], self.poly[idx])

    def value(self, t: np.ndarray | float) -> np.ndarray:
        """phi at times t: shape (N, p) for scalar t, (T, N, p) for t of shape (T,)."""
        t = np.asarray(t, dtype=float)
        tt = t[..., None, None, None]
        if self.amp.shape[-1] == 1:  # one sinusoid per component: skip the reduction
            s = self.amp[..., 0] * np.sin(self.omega[..., 0] * tt[..., 0] + self.phase[..., 0])
        else:
            s = (self.amp * np.sin(self.omega * tt + self.phase)).sum(axis=-1)
        if self.poly.shape[-1] == 1 and not self.poly.any():
            return s
        return s + _polyval(self.poly, t)

    def derivative(self, t: np.ndarray | float) -> np.ndarray:
        """d phi / dt at times t, same shapes as :meth:`value`."""
        t = np.asarray(t, dtype=float)
        tt = t[..., None, None, None]
        s = (self.amp * self.omega * np.cos(self.omega * tt + self.phase)).sum(axis=-1)
        D = self.poly.shape[-1]
        if D > 1:
            dcoef = self.poly[..., 1:] * np.arange(1, D)
            s = s + _polyval(dcoef, t)
        return s


class PhiClock:
    """phi(t_k) round by round, as both the simulator and an agent evaluate it.

    The arithmetic is :func:`dat_mesh.model.kernels.phi_rows` (exact sin at every 256th round,
    angle-addition rotation in between): sequential rounds cost a few multiplications per
    sinusoid instead of a libm sin, and any round reached out of order gives the same bits.
    ``kern`` is :data:`dat_mesh.model.kernels.PLAIN` or the compiled kernels.
    """

    def __init__(self, bank: ReferenceBank, h: float, kern=None):
        self.kern = kern or kernels.PLAIN
        self.h = float(h)
        self.bank = bank
        sh = np.empty_like(bank.omega)
        ch = np.empty_like(bank.omega)
        self.kern.rotor_constants(bank.omega, self.h, sh, ch)
        # the rotation's running values (rs, rc) live in it, so it is this clock's own
        self._rotor = kernels.Rotor(bank.amp, bank.omega, bank.phase, bank.poly,
                                    bool(bank.poly.any()), sh, ch, np.zeros_like(bank.omega),
                                    np.zeros_like(bank.omega))
        self.last: int | None = None
        self.phi_last = np.zeros((bank.n, bank.dim))

    def into(self, k: int, z: np.ndarray, phi: np.ndarray, x: np.ndarray) -> None:
        """Write phi at round k into phi (N, p) and x = z + phi into x."""
        if k == self.last:  # the same round again (a real-time agent publishes, then steps)
            phi[...] = self.phi_last
            np.add(z, phi, out=x)  # the kernel's z + phi, the same operation
            return
        fresh = self.last is None or k != self.last + 1
        self.kern.phi_rows(self._rotor, int(k), fresh, self.h, z, kernels.Frame(phi, x))
        self.last = int(k)
        self.phi_last = phi.copy()

    def rotor(self) -> kernels.Rotor:
        """The arrays of the rotation, for a kernel pass that advances this clock itself
        (:func:`dat_mesh.model.kernels.advance_rows`)."""
        return self._rotor

    def __call__(self, k: int) -> np.ndarray:
        """phi at round k, a new (N, p) array."""
        return self.x_phi(k, np.zeros((self.bank.n, self.bank.dim)))[1]

    def x_phi(self, k: int, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, phi) at round k for internal states z (N, p): new arrays."""
        phi = np.empty((self.bank.n, self.bank.dim))
        x = np.empty_like(phi)
        self.into(k, np.ascontiguousarray(z, float), phi, x)
        return x, phi


class RowPhi:
    """:class:`PhiClock` for one agent (a bank of n = 1) on Python floats: the same element
    functions (:func:`~dat_mesh.model.kernels.anchored`, :func:`~dat_mesh.model.kernels.rotate`,
    :func:`~dat_mesh.model.kernels.polynomial`) in :func:`~dat_mesh.model.kernels.phi_rows`'
    order, so the same bits round by round, without numpy's per-element cost (what a
    real-time agent pays every tick)."""

    def __init__(self, bank: ReferenceBank, h: float):
        if bank.n != 1:
            raise DatMeshError(f"RowPhi is one agent's clock; the bank has {bank.n} agents")
        self.h = float(h)
        self.p, self.m = bank.dim, int(bank.amp.shape[2])
        sh = np.empty_like(bank.omega)
        ch = np.empty_like(bank.omega)
        kernels.PLAIN.rotor_constants(bank.omega, self.h, sh, ch)
        # per component q: its sinusoids' constants and running (amp sin, amp cos), floats
        self._amp, self._om, self._ph = (a[0].tolist() for a in (bank.amp, bank.omega, bank.phase))
        self._sh, self._ch = sh[0].tolist(), ch[0].tolist()
        self._rs = [[0.0] * self.m for _ in range(self.p)]
        self._rc = [[0.0] * self.m for _ in range(self.p)]
        self._poly = np.ascontiguousarray(bank.poly[0]) if bank.poly.any() else None
        self.last: int | None = None
        self.phi_last: list[float] = [0.0] * self.p

    def phi(self, k: int) -> list[float]:
        """phi at round k, (p,) floats."""
        if k == self.last:
            return self.phi_last
        fresh = self.last is None or k != self.last + 1
        off = k % kernels.ANCHOR_EVERY
        anchor = fresh or off == 0
        h = self.h
        ta = (k - off) * h
        t = k * h
        out = [0.0] * self.p
        for q in range(self.p):
            amp, om, ph0, sh, ch = self._amp[q], self._om[q], self._ph[q], self._sh[q], self._ch[q]
            rs, rc = self._rs[q], self._rc[q]
            val = 0.0
            for j in range(self.m):
                if anchor:
                    s0, c0 = kernels.anchored(amp[j], om[j], ph0[j], ta, off, sh[j], ch[j])
                else:
                    s0, c0 = kernels.rotate(rs[j], rc[j], sh[j], ch[j])
                rs[j] = s0
                rc[j] = c0
                val = val + s0
            pv = kernels.polynomial(self._poly, q, t) if self._poly is not None else 0.0
            out[q] = val + pv
        self.last = int(k)
        self.phi_last = out
        return out

    def x_phi(self, k: int, z: list[float]) -> tuple[list[float], list[float]]:
        """(x, phi) at round k for the internal state z (p,): x = z + phi (eq. 5b)."""
        ph = self.phi(k)
        return [zq + pq for zq, pq in zip(z, ph, strict=True)], ph


def _polyval(coef: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Horner evaluation of ascending coefficients (N, p, D+1) at t (scalar or (T,))."""
    tt = t[..., None, None]
    acc = np.zeros(np.broadcast_shapes(tt.shape, coef.shape[:-1]))
    for k in range(coef.shape[-1] - 1, -1, -1):
        acc = acc * tt + coef[..., k]
    return acc


@dataclass(frozen=True)
class Term:
    """One additive term of one agent's reference in one dimension (scenario-level)."""

    kind: str  # "sin" | "cos" | "poly" | "const"
    dim: int = 0
    amp: float = 0.0
    omega: float = 0.0
    phase: float = 0.0
    coeffs: tuple[float, ...] = ()


def build_bank(terms_per_agent: list[list[Term]], dim: int) -> ReferenceBank:
    """Assemble a dense ReferenceBank from per-agent term lists (cos = sin shifted by pi/2)."""
    n = len(terms_per_agent)
    m = 1
    d = 1
    for terms in terms_per_agent:
        per_dim = np.zeros(dim, int)
        for term in terms:
            if term.kind in ("sin", "cos"):
                per_dim[term.dim] += 1
            elif term.kind == "poly":
                d = max(d, len(term.coeffs))
        m = max(m, int(per_dim.max(initial=0)))
    amp = np.zeros((n, dim, m))
    omega = np.zeros((n, dim, m))
    phase = np.zeros((n, dim, m))
    poly = np.zeros((n, dim, d))
    for i, terms in enumerate(terms_per_agent):
        used = np.zeros(dim, int)
        for term in terms:
            k = term.dim
            if term.kind in ("sin", "cos"):
                j = used[k]
                used[k] += 1
                amp[i, k, j] = term.amp
                omega[i, k, j] = term.omega
                phase[i, k, j] = term.phase + (np.pi / 2 if term.kind == "cos" else 0.0)
            elif term.kind == "poly":
                poly[i, k, : len(term.coeffs)] += np.asarray(term.coeffs, float)
            elif term.kind == "const":
                poly[i, k, 0] += term.amp
            else:
                raise DatMeshError(f"unknown reference term kind {term.kind!r}")
    return ReferenceBank(amp, omega, phase, poly)


def eq48_terms(n: int = 6) -> list[list[Term]]:
    """The paper's eq. (48): a_i sin / cos(omega_i t + psi_i), a_i=(i-1)/2-4, omega_i=(i+1)/4."""
    out = []
    for i in range(1, n + 1):
        a = (i - 1) / 2 - 4
        w = (i + 1) / 4
        psi = np.pi * i / 3 - np.pi
        out.append([Term("sin" if i <= 3 else "cos", 0, a, w, psi)])
    return out


def ugv_terms() -> list[list[Term]]:
    """Section V-C: the four UGV trajectories phi_1..phi_4 in the plane (p = 2)."""

    def leg(dim: int, sgn: float, w: float, slope: float, c: float) -> list[Term]:
        return [Term("sin", dim, sgn, w, 0.0), Term("poly", dim, coeffs=(c, slope))]

    return [
        leg(0, 1, 0.2, 0.75, 2.0) + leg(1, -1, 0.1, 0.4, 1.0),
        leg(0, -1, 0.3, 0.75, -1.0) + leg(1, 1, 0.2, 0.4, 2.0),
        leg(0, -1, 0.1, 0.75, -2.0) + leg(1, 1, 0.2, 0.4, -1.0),
        leg(0, 1, 0.2, 0.75, 1.0) + leg(1, -1, 0.3, 0.4, -2.0),
    ]


def random_bank(n: int, dim: int, seed: int) -> ReferenceBank:
    """Seeded random sinusoids a sin(w t + psi) (a in [-4, 4], w in [0.1, 1.5]) for large-N sweeps."""
    rng = np.random.default_rng([int(seed), 0x5EED])
    shape = (n, dim, 1)
    return ReferenceBank(rng.uniform(-4, 4, shape), rng.uniform(0.1, 1.5, shape),
                         rng.uniform(-np.pi, np.pi, shape), np.zeros((n, dim, 1)))


REFERENCE_PRESETS = {"eq48": eq48_terms, "ugv": lambda n=4: ugv_terms()}


# --------------------------------------------------------------------------- disturbances


def observability_rank(A: np.ndarray, C: np.ndarray) -> int:
    s = A.shape[0]
    obs = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(s)])
    return int(np.linalg.matrix_rank(obs))


@dataclass(frozen=True)
class Exosystem:
    """Harmonic disturbance generator (eq. 7): xi' = A xi, d = C xi, exact d = C expm(A t) xi0.

    The exact solution is evaluated in modal form, d(t) = Re(sum_k c_k exp(lambda_k t)), which
    is vectorised over times and agents; a defective A falls back to expm per time.
    """

    A: np.ndarray  # (s, s)
    C: np.ndarray  # (1, s)
    _modes: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lam, V = np.linalg.eig(self.A)
        modes = (lam, (self.C @ V)[0], np.linalg.inv(V)) if np.linalg.cond(V) < 1e8 else None
        object.__setattr__(self, "_modes", modes)

    def value(self, tau: np.ndarray, xi0: np.ndarray) -> np.ndarray:
        """d at local times tau (T,) for initial states xi0 (..., s): shape (T, ...)."""
        tau = np.asarray(tau, float)
        if self._modes is not None:
            # d = Re sum_k c_k e^{lambda_k t} = sum_k (Re c_k Re e - Im c_k Im e), in real arithmetic
            lam, cv, Vinv = self._modes
            coef = cv * (xi0 @ Vinv.T)  # (..., s)
            ex = np.exp(np.multiply.outer(tau, lam))  # (T, s)
            er = ex.real.reshape((tau.shape[0],) + (1,) * (xi0.ndim - 1) + (lam.shape[0],))
            ei = ex.imag.reshape(er.shape)
            cr, ci = coef.real, coef.imag
            out = cr[..., 0] * er[..., 0] - ci[..., 0] * ei[..., 0]
            for k in range(1, lam.shape[0]):
                out = out + (cr[..., k] * er[..., k] - ci[..., k] * ei[..., k])
            return out
        import scipy.linalg as sla  # only for a defective A

        out = np.empty((tau.shape[0],) + xi0.shape[:-1])
        for k, t in enumerate(tau):
            out[k] = (xi0 @ sla.expm(self.A * t).T @ self.C.T)[..., 0]
        return out


def eq49(t: np.ndarray) -> np.ndarray:
    """The paper's closed form (49): 2.5 cos(1) sin(2t) + 2.5 sin(1) cos(2t)."""
    return 2.5 * np.cos(1) * np.sin(2 * t) + 2.5 * np.sin(1) * np.cos(2 * t)


def fdia_value(kind: str, tau: np.ndarray, par: dict[str, np.ndarray]) -> np.ndarray:
    """FDIA families satisfying Assumption 3 (bounded, derivative in L2), at local times tau.

    ``par`` values broadcast against the target shape (n_targets, p); the result is
    (T, n_targets, p).
      - ``eq50``:     a (1 - cos(b tau) exp(-c tau))                       (eq. 50)
      - ``bias`` / ``step``: value                                          (a constant from start)
      - ``ramp``:     value * min(tau / rise, 1)                             (ramp to a constant)
      - ``decaying``: value + amp exp(-decay tau) sin(omega tau + phase)   (decaying oscillation)
    """
    tt = np.asarray(tau, float)[:, None, None]
    if kind == "eq50":
        return par["a"] * (1 - np.cos(par["b"] * tt) * np.exp(-par["c"] * tt))
    if kind in ("bias", "step"):
        return np.broadcast_to(par["value"], np.broadcast_shapes(tt.shape, par["value"].shape)).copy()
    if kind == "ramp":
        return par["value"] * np.minimum(tt / par["rise"], 1.0)
    if kind == "decaying":
        return par["value"] + par["amp"] * np.exp(-par["decay"] * tt) * np.sin(
            par["omega"] * tt + par["phase"]
        )
    raise DatMeshError(f"unknown FDIA kind {kind!r}")
