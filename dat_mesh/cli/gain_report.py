"""``dat-mesh gains``: which of a scenario's gains satisfy which condition of Theorems 1 and 2."""

from __future__ import annotations

import textwrap

import numpy as np
from rich.markup import escape
from rich.table import Table

from dat_mesh.console import console, fit, fmt
from dat_mesh.model import gains
from dat_mesh.spec.scenario import Scenario

MAX_SAMPLES = 30_001


MAX_PERIOD_SAMPLES = 200_001  # one period of periodic signals, sampled as finely as the horizon


def scenario_gains(sc: Scenario, horizon: float | None = None) -> dict:
    """The alpha bound from the scenario's own signals and the LMIs. The signals are sampled
    over [0, horizon] (default run.duration), or over one whole period when the edge
    differences are periodic with a longer one: then the bound holds for all t."""
    topo = sc.topology()
    n = sc.network.agents
    bank = sc.reference_bank()
    H = float(horizon) if horizon is not None else sc.run.duration
    base = min(MAX_SAMPLES, max(2, int(round(H / sc.run.dt)) + 1))
    period = gains.difference_period(bank, topo.edges)
    window, samples, for_all_t = H, base, period is not None
    if period is not None and period > H:
        samples = int(np.ceil(period / H * (base - 1))) + 1
        window, for_all_t = (period, True) if samples <= MAX_PERIOD_SAMPLES else (H, False)
        samples = samples if for_all_t else base
    t = np.linspace(0.0, window, samples)
    varphi, rho = gains.signal_bounds(bank.value(t), bank.derivative(t), topo.edges)
    lam2 = topo.lambda2()
    lam2c = gains.conservative_lambda2(n)
    g, alpha = sc.law.gamma, sc.law.alpha
    bound = gains.alpha_lower_bound(lam2, varphi, rho, g)
    bound_c = gains.alpha_lower_bound(lam2c, varphi, rho, g)
    rep: dict = {
        "scenario": sc.name,
        "law": sc.law.kind,
        "agents": n,
        "gamma": g,
        "alpha": alpha,
        "horizon": [0.0, sc.run.duration],
        "bound_window": [0.0, window],
        "bound_holds_for_all_t": for_all_t,
        "signals_period": period,
        "bound_window_note": _window_note(window, period, for_all_t),
        "samples": int(t.size),
        "lambda2": lam2,
        "lambda2_conservative": lam2c,
        "varphi": varphi,
        "rho": rho,
        "alpha_bound": bound,
        "alpha_bound_conservative": bound_c,
        "alpha_satisfies_bound": alpha >= bound,
        "alpha_satisfies_conservative_bound": alpha >= bound_c,
        "findings": [],
    }
    f = rep["findings"]
    f.append(rep["bound_window_note"])
    if alpha < bound:
        f.append(f"alpha = {alpha:g} is below the sufficient bound (rho + gamma varphi)/lambda_2 "
                 f"= {bound:.4g} for this scenario's signals (Theorem 1/2 do not certify it; the "
                 "bound is sufficient, not necessary)")
    else:
        f.append(f"alpha = {alpha:g} >= the sufficient bound {bound:.4g}")
    obs = sc.law.observer
    if sc.law.kind == "ad-dat" and obs is not None:
        A, C, K = np.asarray(obs.A), np.asarray(obs.C), np.asarray(obs.K)
        stated = gains.check_lmi11(A, C, K, g, n)
        unw = gains.synthesize_lmi11(A, C, g, n, weighted=False)
        w = gains.synthesize_lmi11(A, C, g, n, weighted=True)
        wk = gains.check_lmi11_weighted(A, C, K, g, n)
        rep["lmi11"] = {
            "scenario_K_as_stated": stated.to_dict(),
            "synthesis_as_stated": unw.to_dict(),
            "synthesis_weighted": w.to_dict(),
            "scenario_K_weighted": wk.to_dict(),
        }
        f.append(f"LMI (11) as stated (V2 = e'e/2) with K = {K.tolist()}: "
                 f"{'feasible' if stated.feasible else 'infeasible'} (max eig of Psi "
                 f"{stated.margin:.4g})")
        f.append(f"LMI (11) as stated, synthesis of K: {'feasible' if unw.feasible else 'infeasible'}"
                 f" ({unw.status}). {unw.reason}")
        f.append(f"weighted LMI (11) (V2 = e'Pe/2, Y = PK): "
                 f"{'feasible' if w.feasible else 'infeasible'}, margin {w.margin:.4g}, "
                 f"K = {w.certificate.get('K')}")
        f.append(f"weighted LMI (11) for the scenario's K = {K.tolist()}: "
                 f"{'feasible' if wk.feasible else 'infeasible'}, margin {wk.margin:.4g}")
    if sc.law.kind == "aa-dat" and sc.law.eso is not None:
        b1, b2 = sc.law.eso.beta1, sc.law.eso.beta2
        chk = gains.check_lmi26(b1, b2, g, n)
        syn = gains.synthesize_lmi26(g, n)
        rep["lmi26"] = {"scenario_betas": chk.to_dict(), "synthesis": syn.to_dict()}
        f.append(f"LMI (26) for beta = ({b1:g}, {b2:g}): "
                 f"{'feasible' if chk.feasible else 'infeasible'} ({chk.status}), margin "
                 f"{chk.margin:.4g}")
        beta = syn.certificate.get("beta")
        f.append(f"LMI (26) synthesis: beta = {np.round(beta, 4).tolist() if beta else None}, "
                 f"margin {syn.margin:.4g}. {syn.reason}")
    return rep


def _window_note(window: float, period: float | None, for_all_t: bool) -> str:
    """Over what times varphi, rho and so the alpha bound were taken, and what that means."""
    if for_all_t:
        what = (f"periodic with period {period:.4g} s" if period else "constant")
        return (f"the bound holds for all t: the signals' edge differences are {what}, and "
                f"t in [0, {window:.4g}] covers a whole period")
    why = ("are periodic, but their period is too long to sample" if period is not None else
           "are not periodic (a polynomial term, or incommensurate frequencies)")
    return (f"the bound holds over t in [0, {window:.4g}] only: the signals' edge differences "
            f"{why}, and Theorem 1 needs their supremum over all t, which can be larger "
            "(try a longer --horizon)")


def print_report(rep: dict) -> None:
    t = Table(title=f"gains for {rep['scenario']} ({rep['law']}, N = {rep['agents']})")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    for k in ("gamma", "alpha", "lambda2", "lambda2_conservative", "varphi", "rho", "alpha_bound",
              "alpha_bound_conservative", "alpha_satisfies_bound"):
        t.add_row(k, fmt(rep[k]))
    a, b = rep["bound_window"]
    t.add_row(escape("bound window [s]"), f"{a:g}..{b:.4g}" + (" (all t)" if rep["bound_holds_for_all_t"]
                                                      else " only"))
    console.print(fit(t))
    for name in ("lmi11", "lmi26"):
        if name not in rep:
            continue
        lt = Table(title=f"LMI ({name[3:]})")
        for c in ("check", "feasible", "status", "margin (max eig)", "certificate"):
            lt.add_column(c)
        for k, r in rep[name].items():
            # the full P is a Kronecker product; the table shows its block
            cert = ", ".join(f"{a}={np.round(np.asarray(b, float), 4).tolist()}"
                             for a, b in r["certificate"].items() if a != "P")
            lt.add_row(k, str(r["feasible"]), r["status"], fmt(r["margin"]), cert)
        console.print(fit(lt))
    for line in rep["findings"]:
        # a hanging indent keeps each finding one visible item at any width
        console.print(textwrap.fill(line, width=max(40, console.width - 1), initial_indent="- ",
                                    subsequent_indent="  ", break_on_hyphens=False),
                      markup=False, highlight=False)
