"""The one adapter between the planner's QPs and PIQP's dense solver.

PIQP (0.7) pitfalls this adapter exists for: an ``update()`` with a wrong shape
only prints a warning and solves the old problem; a ``solve()`` after a failed ``setup()`` crashes
the process; rows whose two bounds are both infinite print a warning on every call. So every array
is checked (shape, finiteness) before PIQP sees it, a failed setup forgets the workspace, and a bad
problem comes back as a status (``STATUS_INVALID``), never as a crash.

The solver is set up once per structure (variables, equalities, inequality rows) and ``update``d
while the structure holds. Inequality rows vary from cycle to cycle (regions), so with
``pad_to > 1`` the row count is rounded up to a multiple of ``pad_to`` with inactive rows (a zero
row with bounds ``[-1, 1]``: always satisfied, and well scaled; huge bounds such as 1e8 make PIQP's
interior point run to its iteration limit). ``pad_to=1`` re-runs setup whenever the count changes
(on these sizes PIQP's setup costs about as much as an update, see bench-planner).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

STATUS_SOLVED = 1
STATUS_INVALID = -100  # rejected before PIQP (shapes, NaN)
STATUS_SETUP_FAILED = -101


class SolverError(RuntimeError):
    """Raised only for misuse of the adapter itself (never for problem data)."""


@dataclass
class SolveResult:
    x: np.ndarray | None
    status: int
    iterations: int
    solve_ms: float
    message: str = ""

    def __iter__(self):
        return iter((self.x, self.status, self.iterations, self.solve_ms))

    @property
    def solved(self) -> bool:
        return self.status == STATUS_SOLVED and self.x is not None


def check_qp(P, c, A, b, G, h_l, h_u) -> str:
    """Empty string if the arrays are consistent and finite where they must be; else why not."""
    n = c.shape[0] if c.ndim == 1 else -1
    if n < 1:
        return f"c: expected a non-empty vector, got shape {c.shape}"
    if P.shape != (n, n):
        return f"P: expected ({n}, {n}), got {P.shape}"
    if A.ndim != 2 or A.shape[1] != n or b.shape != (A.shape[0],):
        return f"A/b: expected (k, {n}) and (k,), got {A.shape} and {b.shape}"
    if G.ndim != 2 or G.shape[1] != n or h_l.shape != (G.shape[0],) or h_u.shape != h_l.shape:
        return f"G/h: expected (r, {n}), (r,), (r,), got {G.shape}, {h_l.shape}, {h_u.shape}"
    for name, arr in (("P", P), ("c", c), ("A", A), ("b", b), ("G", G)):
        if not np.isfinite(arr).all():
            return f"{name}: non-finite entries"
    if np.isnan(h_l).any() or np.isnan(h_u).any():
        return "h: NaN bounds"
    if (h_l > h_u).any():
        return "h: lower bound above upper bound"
    return ""


class QPSolver:
    """``solve(qp) -> SolveResult``; keeps one PIQP workspace per structure."""

    def __init__(
        self,
        pad_to: int = 1,
        eps_abs: float = 1e-6,
        eps_rel: float = 1e-7,
        max_iter: int = 100,
        preconditioner_iter: int = 10,
    ) -> None:
        if pad_to < 1:
            raise SolverError("pad_to must be >= 1")
        self.pad_to = int(pad_to)
        self.eps_abs = eps_abs
        self.eps_rel = eps_rel
        self.max_iter = max_iter
        self.preconditioner_iter = preconditioner_iter
        self._solver = None
        self._key: tuple | None = None
        self.setups = 0
        self.updates = 0

    def _new(self):
        import piqp

        s = piqp.DenseSolver()
        s.settings.verbose = False
        s.settings.eps_abs = self.eps_abs
        s.settings.eps_rel = self.eps_rel
        s.settings.max_iter = self.max_iter
        s.settings.preconditioner_iter = self.preconditioner_iter
        return s

    def reset(self) -> None:
        self._solver = None
        self._key = None

    def solve(self, qp) -> SolveResult:
        """Solve a ``qp.QP`` (or anything with P, c, A, b, G, h_l, h_u)."""
        t_start = time.perf_counter()
        P = np.asarray(qp.P, float)
        c = np.asarray(qp.c, float).reshape(-1)
        n = c.size
        A = np.asarray(qp.A, float).reshape(-1, n) if np.size(qp.A) else np.zeros((0, n))
        b = np.asarray(qp.b, float).reshape(-1)
        G = np.asarray(qp.G, float).reshape(-1, n) if np.size(qp.G) else np.zeros((0, n))
        h_l = np.asarray(qp.h_l, float).reshape(-1)
        h_u = np.asarray(qp.h_u, float).reshape(-1)
        why = check_qp(P, c, A, b, G, h_l, h_u)
        if why:
            return SolveResult(None, STATUS_INVALID, 0, _ms(t_start), why)
        # Rows free on both sides would make PIQP print a warning each call: make them inactive.
        free = np.isinf(h_l) & np.isinf(h_u)
        if free.any():
            G = G.copy()
            h_l, h_u = h_l.copy(), h_u.copy()
            G[free] = 0.0
            h_l[free], h_u[free] = -1.0, 1.0
        n_in = G.shape[0]
        cap = n_in
        if self.pad_to > 1:
            cap = -(-max(n_in, 1) // self.pad_to) * self.pad_to
            # Hysteresis of one block, so a count hovering at a boundary does not re-setup.
            if (
                self._key is not None
                and self._key[:2] == (n, A.shape[0])
                and n_in <= self._key[2] <= cap + self.pad_to
            ):
                cap = self._key[2]
        if cap > n_in:
            extra = cap - n_in
            G = np.vstack([G, np.zeros((extra, n))])
            h_l = np.r_[h_l, -np.ones(extra)]
            h_u = np.r_[h_u, np.ones(extra)]
        key = (n, A.shape[0], cap)
        F = np.asfortranarray
        args = (
            F(P),
            c,
            F(A) if A.shape[0] else None,
            b if A.shape[0] else None,
            F(G) if cap else None,
            h_l if cap else None,
            h_u if cap else None,
            None,
            None,
        )
        try:
            if self._solver is None or key != self._key:
                self._solver = None
                self._key = None
                s = self._new()
                s.setup(*args)
                self._solver, self._key = s, key
                self.setups += 1
            else:
                self._solver.update(*args)
                self.updates += 1
            status = self._solver.solve()
        except Exception as exc:  # never solve on a workspace whose setup failed
            self.reset()
            return SolveResult(None, STATUS_SETUP_FAILED, 0, _ms(t_start), repr(exc))
        res = self._solver.result
        code = int(getattr(status, "value", status))
        x = np.array(res.x, dtype=float) if code == STATUS_SOLVED else None
        if x is not None and not np.isfinite(x).all():
            x, code = None, STATUS_INVALID
        return SolveResult(x, code, int(res.info.iter), _ms(t_start))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
