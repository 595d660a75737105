"""The Python side of the shield core: a plant, the shield's options and tubes packed into the
arrays of :func:`sttcbf_gym.shield_core.filter_rows`, and one call per control step.

:class:`RowFilter` is shared by the single shield (one row) and the batched shield (N rows);
it knows nothing of Gymnasium. The arrays are allocated once; a call fills the per-row inputs
and runs the plant's compiled entry on the selected rows.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sttcbf_gym import shield_core as core
from sttcbf_gym.barrier import inner_box_radius, phi_prime_sup, phi_second_sup
from sttcbf_gym.plant import Plant
from sttcbf_gym.plants import double_integrator_dynamics
from sttcbf_gym.tube import Tube
from sttcbf_gym.viability import SpanTables, braking_radius

__all__ = [
    "STATUS_NAMES", "FilterOptions", "RowFilter", "TubeTables", "check_threads", "pack_tubes",
    "ramp_radius",
]  # fmt: skip

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: names of the status codes of :mod:`sttcbf_gym.shield_core`
STATUS_NAMES: tuple[str, ...] = ("optimal", "relaxed", "backup")
#: RowFilter's views of its workspaces and its thread pool (made again in a copy)
_VIEWS = ("cf", "box", "levels", "ci", "nlev", "_spare_par", "_pool")
#: fewest rows per thread: below, a thread's start-up costs more than its rows
MIN_ROWS_PER_THREAD = 64


@dataclass(frozen=True)
class FilterOptions:
    """The shield's parameters (see :class:`sttcbf_gym.shields.STTCBFShield` for each)."""

    alpha: float = 2.0
    k1: float = 2.0
    k2: float = 2.0
    a1: float = 2.0
    a2: float = 2.0
    rho: float = 1e6
    verify: bool = True
    n_verify: int = 4
    b_margin: float = 0.02
    max_tightening: int = 8
    max_error_rate: float | None = None
    ramp_box: bool = True

    @classmethod
    def of_env(cls, base: object, *, alpha: float, k1: float, k2: float, a1: float | None,
               a2: float | None, rho: float, verify: bool, n_verify: int, b_margin: float,
               max_tightening: int, max_error_rate: float | None,
               ramp_box: bool = True) -> FilterOptions:  # fmt: skip
        """The shields' options; a1, a2 not given: the env's barrier's, else the env's own,
        else 2."""
        src = getattr(base, "barrier", None) or base
        return cls(
            alpha=float(alpha), k1=float(k1), k2=float(k2),
            a1=float(a1 if a1 is not None else getattr(src, "a1", 2.0)),
            a2=float(a2 if a2 is not None else getattr(src, "a2", 2.0)),
            rho=float(rho), verify=bool(verify), n_verify=n_verify, b_margin=float(b_margin),
            max_tightening=max_tightening, max_error_rate=max_error_rate,
            ramp_box=bool(ramp_box),
        )  # fmt: skip


def _levels(dt: float, n_verify: int) -> tuple[FloatArray, IntArray, int]:
    """Sub-sample offsets of the verification levels: one sub-interval (the cheapest
    certificate, enough for most steps away from the tube's edge), then the user's four
    levels of n_verify * 4^k sub-intervals (docs/theory.md §7.6). Returns the offsets, the
    sample counts and the index of the user's first level (the one the core tabulates)."""
    user = [n_verify * 4**k + 1 for k in range(4)]
    counts = np.array(([2] if n_verify > 1 else []) + user, dtype=np.int64)
    levels = np.zeros((counts.size, int(counts[-1])))
    for k, c in enumerate(counts):
        # linspace puts 0 and dt exactly: a coarser level's sub-samples are bit-equal to
        # the finer level's that the group table holds
        levels[k, :c] = np.linspace(0.0, dt, int(c))
    return levels, counts, int(counts.size - 4)


class TubeTables:
    """The ``tubes`` tuple of :func:`sttcbf_gym.shield_core.filter_rows`, kept per slot: a
    slot is refilled only when its tube changes (a vector env's pool changes a few slots at
    a time), the arrays grow when the slots or spans outgrow them."""

    def __init__(self) -> None:
        self.refs: list[Tube | None] = []
        self.arrays: tuple[FloatArray, ...] | None = None

    def update(self, tubes: Sequence[Tube],
               on_new: Callable[[Tube], None] | None = None) -> tuple[FloatArray, ...]:
        """The arrays for ``tubes``; ``on_new(tube)`` runs once for every tube that enters
        a slot (before it is used)."""
        if len(tubes) == len(self.refs) and all(map(operator.is_, tubes, self.refs)):
            assert self.arrays is not None
            return self.arrays
        self._fit(tubes)
        for s, tube in enumerate(tubes):
            if self.refs[s] is not tube:
                if on_new is not None:
                    on_new(tube)
                self._fill(s, tube)
        assert self.arrays is not None
        return self.arrays

    def _fit(self, tubes: Sequence[Tube]) -> None:
        n = tubes[0].n
        if any(t.n != n for t in tubes):
            raise ValueError(f"all tubes must have the same n; got {sorted({t.n for t in tubes})}")
        S, K = len(tubes), max(t.n_spans for t in tubes)
        a = self.arrays
        if a is not None and a[0].shape[0] >= S and a[0].shape[1] >= K and a[4].shape[2] == n:
            self.refs += [None] * (S - len(self.refs))
            return
        S2 = max(S, 2 * (0 if a is None else a[0].shape[0]))
        K2 = max(K, 0 if a is None else a[0].shape[1])
        self.arrays = (np.zeros((S2, K2)), np.zeros((S2, K2, 4, 2 * n)),
                       np.ones(S2, dtype=np.int64), np.ones(S2), np.zeros((S2, K2, n)),
                       np.zeros((S2, K2, n)), np.ones((S2, K2, n)), np.zeros((S2, n)))  # fmt: skip
        self.refs = [None] * S

    def _fill(self, s: int, tube: Tube) -> None:
        assert self.arrays is not None
        starts, taylor, n_spans, t_c, rate, accel, r_low, accel_sup = self.arrays
        k = tube.n_spans
        tab = SpanTables.of(tube)
        starts[s, :k], taylor[s, :k] = tube.span_starts, tube.span_taylor
        n_spans[s], t_c[s] = k, tube.t_c
        rate[s, :k], accel[s, :k], r_low[s, :k] = tab.rate, tab.accel, tab.r_low
        accel_sup[s] = tab.accel_sup()
        self.refs[s] = tube


def pack_tubes(tubes: Sequence[Tube]) -> tuple[FloatArray, ...]:
    """The ``tubes`` tuple of :func:`sttcbf_gym.shield_core.filter_rows` for these tubes."""
    return TubeTables().update(tubes)


def ramp_radius(plant: Plant, options: FilterOptions, rate_limit: object) -> float | None:
    """The radius of the ramp box (docs/theory.md §7.11): the inner-box radius of
    {b >= b_margin} where the plant is the shipped double integrator at relative degree 2
    with an input-rate limit (which keeps the braking certificate off,
    :func:`sttcbf_gym.viability.braking_radius`), verification and ``options.ramp_box`` on;
    ``None`` otherwise."""
    if not options.ramp_box or rate_limit is None or not options.verify:
        return None
    if plant.relative_degree != 2 or plant.dynamics is not double_integrator_dynamics:
        return None
    if not 1.0 - math.log(plant.n) / options.a1 > options.b_margin:
        return None  # check_max_b refuses the shield
    return inner_box_radius(options.a1, options.a2, plant.n, options.b_margin)


class RowFilter:
    """The shield core for one plant, its options and N rows (module docstring).

    Args:
        plant: the declared plant.
        options: the shield's parameters.
        dt: control period; w_bar: per-axis disturbance bound.
        lo, hi: physical input bounds (m,); k_diag: diagonal of the QP weight K (m,).
        rate_limit: per-axis bound on input changes between steps (m,) or None.
        n_rows: number of rows.
        threads: threads that share the rows of a :meth:`run` (the compiled entry releases
            the GIL; each thread has its own workspaces; a row's decision does not depend on
            the split). 1: the calling thread alone.
    """

    def __init__(self, plant: Plant, options: FilterOptions, *, dt: float, w_bar: float,
                 lo: ArrayLike, hi: ArrayLike, k_diag: ArrayLike,
                 rate_limit: ArrayLike | None = None, n_rows: int = 1,
                 threads: int = 1) -> None:  # fmt: skip
        m = plant.m
        self.plant, self.options, self.n_rows = plant, options, int(n_rows)
        self.threads = check_threads(threads)
        levels, nlev, table_level = _levels(dt, options.n_verify)
        # W_T0: the sub-samples of the level the core tabulates per group of rows
        head = (levels.shape[0], levels.shape[1], int(nlev[table_level]))
        nf, ni = core.workspace_lengths(plant.n, m, self.n_rows, *head)
        # the core's parameters and work arrays: allocated once, carved by core.workspaces
        self.wf, self.wi = np.zeros(nf), np.zeros(ni, dtype=np.int64)
        self.wi[[core.W_NLEV, core.W_PMAX, core.W_T0]] = head
        # the other threads' workspaces: their parameter heads are copied from these per run
        self._spares = [(np.zeros(nf), self.wi.copy()) for _ in range(self.threads - 1)]
        self._carve()
        self.levels[:], self.nlev[:] = levels, nlev
        self.cf[[core.C_A1, core.C_A2, core.C_ALPHA, core.C_K2]] = (
            options.a1, options.a2, options.alpha, options.k2)  # fmt: skip
        L = phi_prime_sup(options.a2)
        # sup |phi''| + a1 L^2 bounds the curvature of B along a curve (docs/theory.md §2.6)
        H = phi_second_sup(options.a2) + options.a1 * L**2
        va = plant.velocity_authority
        rate = options.max_error_rate
        self.cf[[core.C_WBAR, core.C_L, core.C_H, core.C_DT, core.C_BMARGIN, core.C_RHO,
                 core.C_VAUTH, core.C_MAXRATE]] = (
            w_bar, L, H, dt, options.b_margin, options.rho, math.nan if va is None else va,
            math.nan if rate is None else rate)  # fmt: skip
        # relative degree 2, double integrator: the braking certificate (docs/theory.md §10.6)
        # replaces the heuristic error-rate box unless a max_error_rate is given
        brho = braking_radius(plant, options.a1, options.a2, options.b_margin,
                              verify=options.verify, rate_limit=rate_limit)  # fmt: skip
        #: the braking certificate's inner-box radius, None where it is off (cf packs it as NaN)
        self.braking_rho: float | None = brho
        self.cf[core.C_BRHO] = math.nan if brho is None else brho
        if brho is not None and rate is None:
            self.cf[core.C_MAXRATE] = 0.0
        #: the ramp box's radius (docs/theory.md §7.11), None where it is off (cf: NaN)
        self.ramp_radius: float | None = ramp_radius(plant, options, rate_limit)
        self.cf[core.C_RAMP] = math.nan if self.ramp_radius is None else self.ramp_radius
        self.ci[:] = (plant.relative_degree, int(options.verify), options.max_tightening,
                      core.MODE_FILTER, table_level)  # fmt: skip
        self.box[:] = math.nan
        self.box[core.BOX_LO] = np.asarray(lo, dtype=np.float64)
        self.box[core.BOX_HI] = np.asarray(hi, dtype=np.float64)
        self.box[core.BOX_K] = np.asarray(k_diag, dtype=np.float64)
        if rate_limit is not None:
            self.box[core.BOX_RATE] = np.asarray(rate_limit, dtype=np.float64)
        N = self.n_rows
        self.X = np.zeros((N, plant.state_size))
        self.P = np.zeros((N, plant.param_size))
        self.rowf = np.zeros((N, core.N_ROWF))
        self.rowf[:, core.R_K1] = options.k1
        self.UR = np.zeros((N, m))
        self.UP = np.zeros((N, m))
        self.slot = np.zeros(N, dtype=np.int64)
        self.U = np.zeros((N, 3, m))  # executed input, step box lower, upper
        self.outf = np.zeros((N, core.N_OUTF))
        self.outi = np.zeros((N, core.N_OUTI), dtype=np.int64)
        self.all_rows = np.arange(N, dtype=np.int64)
        self._tubes: tuple[FloatArray, ...] | None = None
        self._tables = TubeTables()

    def _carve(self) -> None:
        """``cf``, ``box``, ``levels``, ``ci``, ``nlev``: views of the workspaces' heads (what
        the core reads; writing them sets its parameters)."""
        self.cf, self.box, self.levels, self.ci, self.nlev = self._params(self.wf, self.wi)
        self._spare_par = [self._params(wf, wi) for wf, wi in self._spares]
        self._pool: ThreadPoolExecutor | None = None

    def _params(self, wf: FloatArray, wi: IntArray) -> tuple[NDArray[Any], ...]:
        """The parameter views (cf, box, levels, ci, nlev) of the workspaces wf, wi."""
        return core.workspaces(wf, wi, self.plant.n, self.plant.m, self.n_rows,
                               int(wi[core.W_NLEV]), int(wi[core.W_PMAX]),
                               int(wi[core.W_T0]), False)[0]  # fmt: skip

    def __getstate__(self) -> dict[str, Any]:
        # the heads are views of the workspaces: a copy carves its own from its copies
        return {k: v for k, v in self.__dict__.items() if k not in _VIEWS}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._carve()

    def set_tubes(self, tubes: Sequence[Tube],
                  on_new: Callable[[Tube], None] | None = None) -> None:  # fmt: skip
        """The tubes the rows refer to through ``slot`` (a slot is refilled only when its tube
        changes; ``on_new`` runs on each tube that enters)."""
        self._tubes = self._tables.update(tubes, on_new)

    def entry_args(self) -> tuple[object, ...]:
        """The arguments :meth:`run` passes to ``plant.entry`` for all rows, the mode read from
        ``ci[I_MODE]`` (a caller that runs the same rows every step calls
        ``plant.entry(*args)`` itself; valid until the next :meth:`set_tubes`)."""
        if self._tubes is None:
            raise RuntimeError("no tube: call set_tubes() first")
        return (self.all_rows, self.X, self.P, self.rowf, self.UR, self.UP, self.slot,
                self._tubes, self.wf, self.wi, self.U, self.outf, self.outi)  # fmt: skip

    def run(self, rows: IntArray | None = None, mode: int = core.MODE_FILTER) -> None:
        """Run the compiled entry on ``rows`` (default: all) with the current inputs, split
        over :attr:`threads` threads where each gets at least ``MIN_ROWS_PER_THREAD`` rows."""
        if self._tubes is None:
            raise RuntimeError("no tube: call set_tubes() first")
        self.ci[core.I_MODE] = mode
        rows = self.all_rows if rows is None else rows
        k = min(self.threads, rows.size // MIN_ROWS_PER_THREAD)
        if k <= 1:
            self._run_chunk(rows, self.wf, self.wi)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="sttcbf-rows")
        chunks = np.array_split(rows, k)
        own = (self.cf, self.box, self.levels, self.ci, self.nlev)
        futures = []
        # k - 1 <= threads - 1 chunks for the spare workspaces
        for chunk, (wf, wi), par in zip(chunks[1:], self._spares, self._spare_par, strict=False):
            for dst, src in zip(par, own, strict=True):
                dst[...] = src  # the parameters as set on this filter's own workspaces
            futures.append(self._pool.submit(self._run_chunk, chunk, wf, wi))
        try:
            self._run_chunk(chunks[0], self.wf, self.wi)
        finally:  # every chunk ends before run returns, also when this thread's chunk raised
            errors = [fut.exception() for fut in futures]
        for err in errors:
            if err is not None:
                raise err

    def close(self) -> None:
        """Stop the threads of threaded runs (a later :meth:`run` starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def _run_chunk(self, rows: IntArray, wf: FloatArray, wi: IntArray) -> None:
        self.plant.entry(rows, self.X, self.P, self.rowf, self.UR, self.UP, self.slot,
                         self._tubes, wf, wi, self.U, self.outf, self.outi)  # fmt: skip


def check_threads(threads: object) -> int:
    """``threads`` as an int >= 1, or a ValueError that says what is valid."""
    if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
        raise ValueError(f"threads must be an int >= 1 (1: no extra thread), got {threads!r}")
    return int(threads)
