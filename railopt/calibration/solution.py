"""What every calibration solver reports: the convergence history and its callback."""

from __future__ import annotations

import time


def best_so_far(history):
    """[(seconds, objective)] → the same with the best objective reached by then."""
    best = []
    for s, f in history:
        best.append((s, min(f, best[-1][1]) if best else f))
    return best


def ipopt_report(sol, stats: dict, history, t0: float, c0: float) -> dict:
    """The report of an IPOPT solve through CasADi: objective, convergence, history,
    evaluations, iterations, status, wall and CPU seconds since ``t0`` / ``c0``."""
    return {
        "objective": float(sol["f"]),
        "converged": bool(stats.get("success", False)),
        "history": best_so_far(history),
        "evaluations": int(stats.get("n_call_nlp_f", 0)),
        "iterations": int(stats.get("iter_count", 0)),
        "status": stats.get("return_status", ""),
        "seconds": time.perf_counter() - t0,
        "cpu_seconds": time.process_time() - c0,
    }


def iteration_callback(nx: int, ng: int, history: list, t0: float):
    """A CasADi ``iteration_callback`` appending (wall seconds since ``t0``, objective)."""
    import casadi as ca

    class _Iter(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("iter_cb", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            if name in ("x", "lam_x"):
                return ca.Sparsity.dense(nx)
            if name in ("g", "lam_g"):
                return ca.Sparsity.dense(ng)
            return ca.Sparsity(0, 0)

        def eval(self, arg):
            history.append((time.perf_counter() - t0, float(arg[1])))
            return [0]

    return _Iter()
