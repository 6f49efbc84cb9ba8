"""The arithmetic of one step as plain loops over arrays: written once, run two ways.

An agent process calls these functions as ordinary Python on its own row. The simulator calls
the very same functions compiled by numba (:func:`compiled`) over all N rows. They use only
IEEE-754 arithmetic in a fixed order per element and libm's sin, cos and tanh (the ones numba
calls too), never numpy's vector versions, so the two ways agree bit for bit. That is what lets
a lock-step networked run reproduce the simulator exactly even with the discontinuous sign
switch, where one differing last bit would flip a sign and grow.

The mathematics is in element functions, one per equation, on the scalars of one element
(agent, dimension): :func:`sigma` (eq. 5c, Remark 11), :func:`control` (eq. 5c, 6c, 24c),
:func:`dat_euler` (eq. 5a), :func:`dobc_estimate` and :func:`dobc_update` (the disturbance
observer, eq. 8), :func:`eso_update` (the ESO, eq. 25), :func:`anchored` and :func:`rotate`
(the references' sinusoids, :class:`dat_mesh.model.signals.PhiClock`), :func:`polynomial`.
:func:`law_element` composes the law's step of one element from them; the laws are named in
the registry :data:`dat_mesh.model.laws.LAWS`, which maps each to its code here (DAT, AD_DAT, AA_DAT).

The drivers loop those over the rows: :func:`couple_edges` (the coupling sums),
:func:`step_rows` (the law alone, what an agent runs), :func:`phi_rows` (the references and x
alone) and :func:`advance_rows` (the law, then the references of the next round, in one pass:
at large N a round is bound by memory traffic, not arithmetic). Compiled, the element functions
are inlined into the drivers (``inline="always"``), so a pass is the same machine loop as one
written by hand. They take scalars, not arrays, for a measured reason: numba counts references
to every array passed to a function, two atomic operations per array per call, which made a
per-element call with array arguments over 20 times slower than the loop itself. The arrays
stay in the drivers, which load and store; the few elements that take arrays (an exosystem of
size s != 2, a polynomial reference) run only when a scenario has one.

Arrays travel in named tuples (:class:`Gains`, :class:`LawArrays`, :class:`RoundIO`,
:class:`Rotor`, :class:`Frame`); everything writes into C-contiguous arrays the caller owns
(the drivers take flat views of them: numba indexes 1-D arrays much faster); nothing allocates
in the loops.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np

SWITCH_CODES = {"sign": 0, "tanh": 1, "sat": 2}  # eq. 5c as written; Remark 11's smooth forms

# the kernels' codes of the laws; dat_mesh.model.laws.LAWS maps the names to them
DAT, AD_DAT, AA_DAT = 0, 1, 2

# phi is evaluated exactly (libm sin) every ANCHOR_EVERY rounds and advanced between anchors
# by the angle-addition rotation; the drift over 255 rotations is a few ulps.
ANCHOR_EVERY = 256


# ----------------------------------------------------------------------------- arguments


class Gains(NamedTuple):
    """One law's gains as the kernels read them (unused ones zero or empty)."""

    alpha: float  # coupling gain (eq. 5c)
    gamma: float  # damping of z (eq. 5a)
    K: np.ndarray  # (s,) observer gain (eq. 8); AD-DAT only
    C: np.ndarray  # (s,) the exosystem's output row (eq. 7)
    AKC: np.ndarray  # (s, s) A - K C (eq. 8a)
    beta1: float  # ESO gains (eq. 25); AA-DAT only
    beta2: float


class Dobc2(NamedTuple):
    """The disturbance observer's gains for the paper's two-state exosystem (eq. 49) as
    scalars: K, C and A - K C, read once per pass (see :func:`dobc2`)."""

    k0: float
    k1: float
    c0: float
    c1: float
    m00: float
    m01: float
    m10: float
    m11: float


def dobc2(g):
    """Gains' K, C, A - K C as a :class:`Dobc2` (zeros unless s = 2)."""
    if g.K.shape[0] != 2:
        return Dobc2(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return Dobc2(g.K[0], g.K[1], g.C[0], g.C[1], g.AKC[0, 0], g.AKC[0, 1], g.AKC[1, 0],
                 g.AKC[1, 1])


class LawArrays(NamedTuple):
    """The law's state, updated in place: z (n, p); the observers' w (n, p, s) (AD-DAT), z-hat
    and delta-hat (n, p) (AA-DAT), empty or zero stand-ins for a law without them."""

    z: np.ndarray
    w: np.ndarray
    zhat: np.ndarray
    dh: np.ndarray


class RoundIO(NamedTuple):
    """One round's inputs and outputs, (n, p) each: the coupling sum S and the control-channel
    input d in; the control u and the observer's estimate est (d-hat or delta-hat) out."""

    S: np.ndarray
    d: np.ndarray
    u: np.ndarray
    est: np.ndarray


class Rotor(NamedTuple):
    """The references' sinusoids (amp, omega, phase: (n, p, M)), polynomial (n, p, D+1),
    one-step rotation (sh, ch = sin, cos of omega h) and running (rs, rc = amp sin, amp cos of
    each angle at the last round evaluated). ``has_poly`` false skips an all-zero polynomial."""

    amp: np.ndarray
    omega: np.ndarray
    phase: np.ndarray
    poly: np.ndarray
    has_poly: bool
    sh: np.ndarray
    ch: np.ndarray
    rs: np.ndarray
    rc: np.ndarray


class Frame(NamedTuple):
    """The references phi and the estimates x = z + phi (eq. 5b) of one round, (n, p)."""

    phi: np.ndarray
    x: np.ndarray


# ----------------------------------------------------------------------------- elements
#
# Scalars in, scalars out: compiled, numba inlines them into the drivers' loops with no
# reference counting (an array argument would cost two atomic operations per call).


def sigma(v, sw, width):
    """sign(v) (sw 0, eq. 5c), tanh(v / width) (sw 1, Remark 11) or clip(v / width, -1, 1)."""
    if sw == 0:
        return 1.0 * (v > 0.0) - 1.0 * (v < 0.0)  # no branch to mispredict
    if sw == 1:
        return math.tanh(v / width)
    return min(max(v / width, -1.0), 1.0)


def control(alpha, S, e):
    """u = -alpha S - e: eq. 5c (e = 0), 6c (e = d-hat), 24c (e = delta-hat)."""
    return -alpha * S - e


def dat_euler(z, u, d, gamma, h):
    """Remark 10's forward-Euler step of eq. 5a (6a, 24a): z' = -gamma z + u + d.

    Returns (z_{k+1}, v) with v = -gamma z + u, the model's z' without d (eq. 8a needs it)."""
    v = -gamma * z + u
    return z + h * (v + d), v


def dobc_estimate(o, w0, w1, z):
    """The disturbance observer's output (eq. 8b, 8c) for s = 2: xi-hat = K z + w and
    d-hat = C xi-hat. ``o`` is :class:`Dobc2`; returns (d-hat, xi-hat_0, xi-hat_1)."""
    x0 = o.k0 * z + w0
    x1 = o.k1 * z + w1
    return o.c0 * x0 + o.c1 * x1, x0, x1


def dobc_update(o, w0, w1, x0, x1, v, h):
    """Remark 10's Euler step of eq. 8a for s = 2: w' = (A - K C) xi-hat - K (-gamma z + u),
    v = -gamma z + u. Returns w at t_{k+1}."""
    return (w0 + h * ((o.m00 * x0 + o.m01 * x1) - o.k0 * v),
            w1 + h * ((o.m10 * x0 + o.m11 * x1) - o.k1 * v))


def eso_update(zh, dh, z, u, gamma, beta1, beta2, h):
    """Remark 10's Euler step of the ESO (eq. 25): with the innovation x-hat - x = z-hat - z
    (phi cancels), z-hat' = -gamma z-hat + u + delta-hat - beta1 (z-hat - z) and
    delta-hat' = -beta2 (z-hat - z). Returns (z-hat, delta-hat) at t_{k+1}."""
    innov = zh - z
    return zh + h * (-gamma * zh + u + dh - beta1 * innov), dh + h * (-beta2 * innov)


def rotate(s, c, sh, ch):
    """One step of a sinusoid's angle addition (PhiClock): (amp sin, amp cos) of the angle
    advanced by omega h, with (sh, ch) = (sin, cos) of omega h."""
    return s * ch + c * sh, c * ch - s * sh


def anchored(amp, omega, phase, ta, off, sh, ch):
    """(amp sin, amp cos) of omega t + phase (eq. 48 and its kin) at t = ta + off h: exact by
    libm at the anchor time ta, then ``off`` rotations."""
    ang = omega * ta + phase
    s0 = amp * math.sin(ang)
    c0 = amp * math.cos(ang)
    for _ in range(off):
        s0, c0 = rotate(s0, c0, sh, ch)
    return s0, c0


# the same two equations for an exosystem of any size s (arrays: the rare, slower path)


def dobc_estimate_s(K, C, w, q, z, xi):
    """eq. 8b, 8c for element q: xi-hat = K z + w[q] into xi (s,); returns d-hat = C xi-hat."""
    s = K.shape[0]
    for b in range(s):
        xi[b] = K[b] * z + w[q, b]
    e = C[0] * xi[0]
    for b in range(1, s):
        e = e + C[b] * xi[b]
    return e


def dobc_update_s(K, AKC, w, q, xi, v, h):
    """eq. 8a for element q, in place on w[q] (s,), ``AKC`` = A - K C."""
    s = K.shape[0]
    for a in range(s):
        acc = AKC[a, 0] * xi[0]
        for b in range(1, s):
            acc = acc + AKC[a, b] * xi[b]
        w[q, a] = w[q, a] + h * (acc - K[a] * v)


def polynomial(c, q, t):
    """sum_j c[q, j] t^j by Horner (ascending powers): a reference's polynomial part."""
    deg = c.shape[1]
    pv = c[q, deg - 1]
    for j in range(deg - 2, -1, -1):
        pv = pv * t + c[q, j]
    return pv


# ----------------------------------------------------------------------------- drivers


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


def law_element(law, o, alpha, gamma, beta1, beta2, h, run, zi, S, d, w0, w1, zh, dh):
    """One element's law at t_k (Remark 10), s = 2 or no disturbance observer:

    - DAT (eq. 5): u = -alpha S, z' = -gamma z + u + d.
    - AD-DAT (eq. 6, 8): u = -alpha S - d-hat and the disturbance observer (w0, w1).
    - AA-DAT (eq. 24, 25): u = -alpha S - delta-hat and the ESO (zh, dh).

    ``run`` false (left, crashed, frozen): the state is kept. Returns
    (u, estimate, z, w0, w1, zh, dh), the state at t_{k+1}."""
    e = 0.0
    x0 = 0.0
    x1 = 0.0
    if law == AD_DAT:
        e, x0, x1 = dobc_estimate(o, w0, w1, zi)
    elif law == AA_DAT:
        e = dh
    u = control(alpha, S, e)
    if not run:
        return u, e, zi, w0, w1, zh, dh
    zn, v = dat_euler(zi, u, d, gamma, h)
    if law == AD_DAT:
        w0, w1 = dobc_update(o, w0, w1, x0, x1, v, h)
    elif law == AA_DAT:
        zh, dh = eso_update(zh, dh, zi, u, gamma, beta1, beta2, h)
    return u, e, zn, w0, w1, zh, dh


def _flat(st, io):
    n, p = st.z.shape
    return (st.z.reshape(-1), st.w.reshape(n * p, st.w.shape[2]), st.zhat.reshape(-1),
            st.dh.reshape(-1), io.S.reshape(-1), io.d.reshape(-1), io.u.reshape(-1),
            io.est.reshape(-1))


def step_rows(law, g, st, io, running, h, want_out, xi):
    """The law's forward-Euler step at t_k for every element: st (LawArrays) in place, io
    (RoundIO) S and d in, u and est out if ``want_out``. Rows with ``running[i]`` false keep
    their state. ``xi`` is scratch (s,) (at least 1) for an exosystem of size s != 2."""
    n, p = st.z.shape
    z, w, zhat, dh, S, d, u, est = _flat(st, io)
    alpha, gamma, beta1, beta2 = g.alpha, g.gamma, g.beta1, g.beta2
    o = dobc2(g)
    general = law == AD_DAT and g.K.shape[0] != 2
    two = law == AD_DAT and not general
    for i in range(n):
        run = running[i]
        for q in range(i * p, i * p + p):
            if general:
                ui, e, zn = law_element_s(g, w, q, xi, run, h, z[q], S[q], d[q])
            else:
                w0 = w[q, 0] if two else 0.0
                w1 = w[q, 1] if two else 0.0
                ui, e, zn, w0, w1, zh, dhn = law_element(law, o, alpha, gamma, beta1, beta2, h,
                                                         run, z[q], S[q], d[q], w0, w1, zhat[q],
                                                         dh[q])
                if two:
                    w[q, 0] = w0
                    w[q, 1] = w1
                elif law == AA_DAT:
                    zhat[q] = zh
                    dh[q] = dhn
            z[q] = zn
            if want_out:
                u[q] = ui
                est[q] = e


def law_element_s(g, w, q, xi, run, h, zi, S, d):
    """AD-DAT (eq. 6, 8) for an exosystem of any size s: element q's (u, d-hat, z at
    t_{k+1}), w[q] in place."""
    e = dobc_estimate_s(g.K, g.C, w, q, zi, xi)
    u = control(g.alpha, S, e)
    if not run:
        return u, e, zi
    zn, v = dat_euler(zi, u, d, g.gamma, h)
    dobc_update_s(g.K, g.AKC, w, q, xi, v, h)
    return u, e, zn


def phi_rows(rot, rnd, fresh, h, z, fr):
    """phi_i at t = rnd h into fr.phi and x = z + phi (eq. 5b) into fr.x, z (n, p).

    (rot.rs, rot.rc) hold amp sin and amp cos of each sinusoid's angle at the previous round;
    at every ANCHOR_EVERY-th round, or when ``fresh`` (they do not hold round rnd - 1), they
    are recomputed exactly at the anchor and rotated forward, so phi is a pure function of the
    round however it is reached: an agent that joins late gets the simulator's bits."""
    n, p = z.shape
    m = rot.amp.shape[2]
    amp, om, ph0, cof, sh, ch, rs, rc = _flat_rotor(rot)
    has_poly = rot.has_poly
    zf, phf, xf = z.reshape(-1), fr.phi.reshape(-1), fr.x.reshape(-1)
    off = rnd % ANCHOR_EVERY
    anchor = fresh or off == 0
    ta = (rnd - off) * h
    t = rnd * h
    for q in range(n * p):
        val = 0.0
        for j in range(q * m, q * m + m):
            if anchor:
                s0, c0 = anchored(amp[j], om[j], ph0[j], ta, off, sh[j], ch[j])
            else:
                s0, c0 = rotate(rs[j], rc[j], sh[j], ch[j])
            rs[j] = s0
            rc[j] = c0
            val = val + s0
        pv = polynomial(cof, q, t) if has_poly else 0.0
        ph = val + pv
        phf[q] = ph
        xf[q] = zf[q] + ph


def advance_rows(law, g, st, io, running, h, want_out, xi, rot, rnd, fresh, fr):
    """Per element, :func:`step_rows`' law step at t_k, then :func:`phi_rows`' phi and x at
    round ``rnd`` with the new z, in one pass over memory (what bounds a round at large N).

    S is zeroed once read, for the next round's :func:`couple_edges` (which then skips its own
    clearing pass); phi is written only if ``want_out`` (x always)."""
    n, p = st.z.shape
    z, w, zhat, dh, S, d, u, est = _flat(st, io)
    alpha, gamma, beta1, beta2 = g.alpha, g.gamma, g.beta1, g.beta2
    o = dobc2(g)
    general = law == AD_DAT and g.K.shape[0] != 2
    two = law == AD_DAT and not general
    m = rot.amp.shape[2]
    amp, om, ph0, cof, sh, ch, rs, rc = _flat_rotor(rot)
    has_poly = rot.has_poly
    phf, xf = fr.phi.reshape(-1), fr.x.reshape(-1)
    off = rnd % ANCHOR_EVERY
    anchor = fresh or off == 0
    ta = (rnd - off) * h
    t = rnd * h
    for i in range(n):
        run = running[i]
        for q in range(i * p, i * p + p):
            # the law at t_k: step_rows' body
            if general:
                ui, e, zn = law_element_s(g, w, q, xi, run, h, z[q], S[q], d[q])
            else:
                w0 = w[q, 0] if two else 0.0
                w1 = w[q, 1] if two else 0.0
                ui, e, zn, w0, w1, zh, dhn = law_element(law, o, alpha, gamma, beta1, beta2, h,
                                                         run, z[q], S[q], d[q], w0, w1, zhat[q],
                                                         dh[q])
                if two:
                    w[q, 0] = w0
                    w[q, 1] = w1
                elif law == AA_DAT:
                    zhat[q] = zh
                    dh[q] = dhn
            z[q] = zn
            S[q] = 0.0
            if want_out:
                u[q] = ui
                est[q] = e
            # phi and x at round rnd: phi_rows' body
            val = 0.0
            for j in range(q * m, q * m + m):
                if anchor:
                    s0, c0 = anchored(amp[j], om[j], ph0[j], ta, off, sh[j], ch[j])
                else:
                    s0, c0 = rotate(rs[j], rc[j], sh[j], ch[j])
                rs[j] = s0
                rc[j] = c0
                val = val + s0
            pv = polynomial(cof, q, t) if has_poly else 0.0
            ph = val + pv
            if want_out:
                phf[q] = ph
            xf[q] = zn + ph


def _flat_rotor(rot):
    n, p = rot.amp.shape[0], rot.amp.shape[1]
    return (rot.amp.reshape(-1), rot.omega.reshape(-1), rot.phase.reshape(-1),
            rot.poly.reshape(n * p, rot.poly.shape[2]), rot.sh.reshape(-1), rot.ch.reshape(-1),
            rot.rs.reshape(-1), rot.rc.reshape(-1))


def rotor_constants(omega, h, sh, ch):
    """sin(omega h), cos(omega h): the one-step rotation of every sinusoid, (n, p, M)."""
    wf, shf, chf = omega.reshape(-1), sh.reshape(-1), ch.reshape(-1)
    for e in range(wf.shape[0]):
        shf[e] = math.sin(wf[e] * h)
        chf[e] = math.cos(wf[e] * h)


# ----------------------------------------------------------------------------- two ways

# called from the drivers with scalars, rows and named tuples; inlined when compiled
_ELEMENTS = ("sigma", "control", "dat_euler", "dobc_estimate", "dobc_update", "eso_update",
             "rotate", "anchored", "dobc_estimate_s", "dobc_update_s", "polynomial",
             "law_element", "law_element_s", "dobc2", "_flat", "_flat_rotor")
_DRIVERS = ("couple_edges", "step_rows", "phi_rows", "advance_rows", "rotor_constants")

PLAIN = SimpleNamespace(**{name: globals()[name] for name in _DRIVERS})
_compiled: SimpleNamespace | None = None


def compiled() -> SimpleNamespace:
    """The same kernels compiled by numba, the element functions inlined into them (cached on
    disk after the first compile).

    Imported lazily: agent processes run the plain versions and never load numba or LLVM.
    """
    global _compiled
    if _compiled is None:
        import types

        import numba

        # the functions' own code objects, run against globals in which every element function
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


#: Up to this many agent-rounds a simulation runs the plain kernels: loading the compiled
#: ones costs a process about 0.8 s of CPU (numba's import 0.27 s, then each kernel's
#: signature from the disk cache), which the plain ones spend on ~90,000 agent-rounds
#: (9 us each for six agents, measured). The same functions, the same bits
#: (tests/model/test_laws.py, tests/sim/test_simulator.py).
PLAIN_AGENT_ROUNDS = 60_000


def for_size(agent_rounds: int) -> SimpleNamespace:
    """The kernels for a simulation of ``agent_rounds``: :data:`PLAIN` up to
    :data:`PLAIN_AGENT_ROUNDS`, else :func:`compiled`; the compiled ones whatever the size
    once this process has loaded them (a test worker, a campaign: no load left to save)."""
    if _compiled is not None or agent_rounds > PLAIN_AGENT_ROUNDS:
        return compiled()
    return PLAIN


def bind(kernel, *args):
    """``kernel`` (compiled) for the types of ``args``, as a callable that skips numba's
    per-call dispatch: it types every named tuple in Python on each call (about 10 us for a
    pass's five), more than a whole round costs at small N. Call it only with arguments of
    those same types and layouts (the simulator's arrays are fixed for a run). A plain
    kernel is its own binding."""
    if not hasattr(kernel, "compile"):
        return kernel
    import numba

    return kernel.compile(tuple(numba.typeof(a) for a in args))
