"""The arithmetic of one step as plain loops over arrays: written once, run two ways.

An agent process calls these functions as ordinary Python on its own row. The simulator calls
the very same functions compiled by numba (:func:`compiled`) over all N rows. They use only
IEEE-754 arithmetic in a fixed order per element and libm's sin, cos and tanh (the ones numba
calls too), never numpy's vector versions, so the two ways agree bit for bit. That is what lets
a lock-step networked run reproduce the simulator exactly even with the discontinuous sign
switch, where one differing last bit would flip a sign and grow.

Two kernels make a round: :func:`couple_edges` (the coupling sums) and :func:`advance_rows`
(the law's step, then the references and x of the next round, in one pass because at large N a
round is bound by memory traffic, not arithmetic). An agent calls them with the parts it needs.

Everything writes into C-contiguous arrays the caller owns (the drivers take flat views of
them: numba indexes 1-D arrays much faster); nothing allocates in the loops.
"""

from __future__ import annotations

import math
from functools import lru_cache
from types import SimpleNamespace

import numpy as np

SWITCH_CODES = {"sign": 0, "tanh": 1, "sat": 2}  # eq. 5c as written; Remark 11's smooth forms
LAW_CODES = {"dat": 0, "ad-dat": 1, "aa-dat": 2}  # eq. 5; eq. 6 + 8; eq. 24 + 25

# phi is evaluated exactly (libm sin) every ANCHOR_EVERY rounds and advanced between anchors
# by the angle-addition rotation; the drift over 255 rotations is a few ulps.
ANCHOR_EVERY = 256

# ----------------------------------------------------------------------------- kernels


def sigma(v, sw, width):
    """sign(v) (sw 0, eq. 5c), tanh(v / width) (sw 1, Remark 11) or clip(v / width, -1, 1)."""
    if sw == 0:
        return 1.0 * (v > 0.0) - 1.0 * (v < 0.0)  # no branch to mispredict
    if sw == 1:
        return math.tanh(v / width)
    return min(max(v / width, -1.0), 1.0)


def couple_edges(x, ea, eb, sw, width, S, zero=True):
    """S_i = sum_{j in N_i} sigma(x_i - x_j), the sum in eq. 5c, 6d and 24d, edge by edge.

    Edge e = (ea[e], eb[e]) with ea < eb adds sigma(x_a - x_b) to S_a and subtracts it from S_b
    (sigma is odd, and IEEE subtraction is exactly antisymmetric, so that is S_b's own term).
    With the edges sorted by (ea, eb), every row receives its terms in ascending neighbour
    order, so one agent summing over its own neighbours gets the same bits. x, S are (n, p);
    ``zero`` false: S is already zero (advance_rows cleared it as it read it).
    """
    p = x.shape[1]
    xf, Sf = x.reshape(-1), S.reshape(-1)
    if zero:
        for q in range(Sf.shape[0]):
            Sf[q] = 0.0
    for e in range(ea.shape[0]):
        a = ea[e] * p
        b = eb[e] * p
        for k in range(p):
            g = sigma(xf[a + k] - xf[b + k], sw, width)
            Sf[a + k] += g
            Sf[b + k] -= g


def advance_rows(do_law, law, alpha, gamma, K, C, AKC, beta1, beta2, h, running,
                 z, w, zhat, dh, S, d, u, est, xi_hat, want_out,
                 do_phi, rnd, fresh, amp, omega, phase, poly, has_poly, sh, ch, rs, rc, phi, x,
                 clear_S=False):
    """Per element (agent, dimension): the law's forward-Euler step at t_k, then phi and x at
    round ``rnd``. One pass over memory, which is what bounds a round at large N.

    The law (``do_law``), Remark 10's Euler step of:

    - DAT (eq. 5): z' = -gamma z + u + d, u = -alpha S.
    - AD-DAT (eq. 6, 8): u = -alpha S - d-hat with d-hat = C xi-hat, xi-hat = K z + w and
      w' = (A - K C) xi-hat - K (-gamma z + u)  (eq. 8a-8c; ``AKC`` = A - K C).
    - AA-DAT (eq. 24, 25): u = -alpha S - delta-hat; with the innovation x-hat - x = z-hat - z
      (phi cancels), z-hat' = -gamma z-hat + u + delta-hat - beta1 (z-hat - z) and
      delta-hat' = -beta2 (z-hat - z).

    z, S, d, u, est, zhat, dh are (n, p), w (n, p, s), ``xi_hat`` scratch (s,). Rows with
    ``running[i]`` false (left, crashed, frozen) keep their state; u_k and the estimate go to
    u and est if ``want_out``.

    The references (``do_phi``): phi_i(t) = sum_m amp sin(omega t + phase) + sum_j c_j t^j at
    t = rnd h into phi, and x = z + phi (eq. 5b) into x. (rs, rc) hold amp sin and amp cos of
    each sinusoid's angle at the previous round; at every ANCHOR_EVERY-th round, or when
    ``fresh`` (they do not hold round rnd - 1), they are recomputed exactly at the anchor and
    rotated forward, so phi is a pure function of the round however it is reached: an agent
    that joins late gets the simulator's bits. ``has_poly`` false skips an all-zero polynomial.
    phi is written only if ``want_out`` or not ``do_law`` (x always).

    ``clear_S``: zero S once read, for the next round's :func:`couple_edges` (saves a pass).
    """
    n, p = z.shape
    s = K.shape[0]
    m = amp.shape[2]
    zf, wf, zhf, dhf = z.reshape(-1), w.reshape(n * p, s), zhat.reshape(-1), dh.reshape(-1)
    Sf, df, uf, ef = S.reshape(-1), d.reshape(-1), u.reshape(-1), est.reshape(-1)
    af, wof, pf = amp.reshape(-1), omega.reshape(-1), phase.reshape(-1)
    shf, chf, sf, cf = sh.reshape(-1), ch.reshape(-1), rs.reshape(-1), rc.reshape(-1)
    deg = poly.shape[2]
    cof, phf, xf = poly.reshape(n * p, deg), phi.reshape(-1), x.reshape(-1)
    off = rnd % ANCHOR_EVERY
    anchor = fresh or off == 0
    ta = (rnd - off) * h
    t = rnd * h
    for i in range(n):
        run = running[i]
        for q in range(i * p, i * p + p):
            zi = zf[q]
            if do_law:
                e = 0.0
                x0 = 0.0
                x1 = 0.0
                if law == 1 and s == 2:  # the paper's exosystem: the general sums, unrolled
                    x0 = K[0] * zi + wf[q, 0]
                    x1 = K[1] * zi + wf[q, 1]
                    e = C[0] * x0 + C[1] * x1
                elif law == 1:
                    for b in range(s):
                        xi_hat[b] = K[b] * zi + wf[q, b]
                    e = C[0] * xi_hat[0]
                    for b in range(1, s):
                        e = e + C[b] * xi_hat[b]
                elif law == 2:
                    e = dhf[q]
                ui = -alpha * Sf[q] - e
                if clear_S:
                    Sf[q] = 0.0
                if want_out:
                    uf[q] = ui
                    ef[q] = e
                if run:
                    v = -gamma * zi + ui
                    zn = zi + h * (v + df[q])
                    zf[q] = zn
                    if law == 1 and s == 2:
                        wf[q, 0] = wf[q, 0] + h * ((AKC[0, 0] * x0 + AKC[0, 1] * x1) - K[0] * v)
                        wf[q, 1] = wf[q, 1] + h * ((AKC[1, 0] * x0 + AKC[1, 1] * x1) - K[1] * v)
                    elif law == 1:
                        for a in range(s):
                            acc = AKC[a, 0] * xi_hat[0]
                            for b in range(1, s):
                                acc = acc + AKC[a, b] * xi_hat[b]
                            wf[q, a] = wf[q, a] + h * (acc - K[a] * v)
                    elif law == 2:
                        zh = zhf[q]
                        innov = zh - zi
                        zhf[q] = zh + h * (-gamma * zh + ui + dhf[q] - beta1 * innov)
                        dhf[q] = dhf[q] + h * (-beta2 * innov)
                    zi = zn
            if do_phi:
                val = 0.0
                for j in range(q * m, q * m + m):
                    if anchor:
                        ang = wof[j] * ta + pf[j]
                        s0 = af[j] * math.sin(ang)
                        c0 = af[j] * math.cos(ang)
                        for _ in range(off):
                            s1 = s0 * chf[j] + c0 * shf[j]
                            c0 = c0 * chf[j] - s0 * shf[j]
                            s0 = s1
                    else:
                        s0 = sf[j] * chf[j] + cf[j] * shf[j]
                        c0 = cf[j] * chf[j] - sf[j] * shf[j]
                    sf[j] = s0
                    cf[j] = c0
                    val = val + s0
                pv = 0.0
                if has_poly:
                    pv = cof[q, deg - 1]
                    for j in range(deg - 2, -1, -1):
                        pv = pv * t + cof[q, j]
                ph = val + pv
                if want_out or not do_law:
                    phf[q] = ph
                xf[q] = zi + ph


def rotor_constants(omega, h, sh, ch):
    """sin(omega h), cos(omega h): the one-step rotation of every sinusoid, (n, p, M)."""
    wf, shf, chf = omega.reshape(-1), sh.reshape(-1), ch.reshape(-1)
    for e in range(wf.shape[0]):
        shf[e] = math.sin(wf[e] * h)
        chf[e] = math.cos(wf[e] * h)


def idle_law(z, h):
    """advance_rows' law arguments (do_law through want_out) for a pass that only evaluates
    phi and x for the states z (n, p) on the time grid of step h."""
    n, p = z.shape
    head, tail = _idle_law_parts(n, p, float(h))
    return head + (z,) + tail


@lru_cache(maxsize=16)
def _idle_law_parts(n, p, h):
    # never written by a pass with do_law false, so one set serves every call
    zeros = np.zeros((n, p))
    return ((False, 0, 0.0, 0.0, np.zeros(0), np.zeros(0), np.zeros((0, 0)), 0.0, 0.0, h,
             np.ones(n, np.bool_)),
            (np.zeros((n, p, 0)), zeros, zeros, zeros, zeros, zeros, zeros, np.zeros(1), False))


@lru_cache(maxsize=16)
def idle_phi(n, p):
    """advance_rows' reference arguments (do_phi through x) for a pass that only steps the law
    (never written by such a pass, so one set serves every call)."""
    none = np.zeros((n, p, 0))
    return (False, 0, False, none, none, none, np.zeros((n, p, 1)), False, none, none, none,
            none, np.zeros((n, p)), np.zeros((n, p)))


# ----------------------------------------------------------------------------- two ways

_ELEMENTS = ("sigma",)  # called from the kernels below with scalars only
_DRIVERS = ("couple_edges", "advance_rows", "rotor_constants")

PLAIN = SimpleNamespace(**{name: globals()[name] for name in _DRIVERS})
_compiled: SimpleNamespace | None = None


def compiled() -> SimpleNamespace:
    """The same kernels compiled by numba, sigma inlined into them (cached on disk after the
    first compile).

    Imported lazily: agent processes run the plain versions and never load numba or LLVM.
    """
    global _compiled
    if _compiled is None:
        import types

        import numba

        # the drivers' own code objects, run against globals in which every element function
        # is its compiled self: compiled code can only call compiled code
        env = dict(globals())

        def rebind(name: str, **opts):
            f = globals()[name]
            g = types.FunctionType(f.__code__, env, name, f.__defaults__, f.__closure__)
            g.__module__, g.__qualname__ = f.__module__, f.__qualname__
            env[name] = numba.njit(cache=True, nogil=True, **opts)(g)
            return env[name]

        for name in _ELEMENTS:
            rebind(name, inline="always")
        _compiled = SimpleNamespace(**{name: rebind(name) for name in _DRIVERS})
    return _compiled
