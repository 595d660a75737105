"""Training and evaluation sweeps, serial or on Ray (``scripts/sweep.py``).

A sweep is a grid (:class:`SweepConfig`): environment ids x ``gym.make`` option sets (spec
seeds / random layouts) x policies (built-ins, SB3 ``.zip`` files and the PPO runs the sweep
trains itself) x shield settings (on/off and the shield's options) x blocks of reset seeds.
One grid point is a **cell**, one row of the result table. A cell is split into **chunks** of
``chunk_episodes`` consecutive seeds; a chunk is the unit of work (one Ray task) and of
storage. Training runs (:class:`TrainGrid`: option sets x training seeds) are Ray tasks too;
their models are shipped back to the driver and evaluated like any SB3 zip.

Guarantees:

* **Determinism.** An episode depends only on its reset seed (the env, the built-in policies
  and the random layouts are all seeded from it; SB3 policies act deterministically by
  default), and chunking depends only on the configuration, so the table is the same with
  1 worker, many workers or the serial executor. Only ``wall_time`` and
  ``steps_per_second`` differ (they are measurements). ``tests/test_sweep.py`` checks it.
* **Resumable.** Every finished chunk is written by the driver to
  ``<out>/chunks/<key>.json`` the moment it arrives, ``key`` being a digest of everything the
  chunk's result depends on (:meth:`Chunk.key`: env, options, policy — an SB3 zip by the
  digest of its files —, shield, seeds, package version). A rerun with the same ``--out``
  skips stored chunks; trained models are kept in ``<out>/train/<key>/`` likewise.
* **Nothing lost when a worker dies.** Ray re-runs a task whose worker process or node died
  (``max_retries``); an attempt ledger (a small Ray actor every task reports to when it
  starts) counts the attempts, and ``sweep.json`` lists every retried chunk. A chunk that
  still fails (retries exhausted, or an exception in the evaluation itself) is reported in
  ``sweep.json`` under ``failures`` with its error, its cell is left out of the table, and the
  run exits non-zero; a rerun redoes exactly the missing chunks.

Outputs in ``--out``: ``evaluation.json``, ``evaluation.csv``, ``episodes.csv`` (the schema of
``scripts/evaluate.py``, :func:`sttcbf_gym.evaluation.write_report`, Wilson intervals per cell),
``sweep.json`` (configuration, cell keys, attempts, failures, timings) and the stores above.
Without ``address`` a local Ray instance with ``workers`` CPUs is started; with it the driver
joins that cluster (every node needs ``sttcbf-gym`` installed, see the README).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from sttcbf_gym import jsonio
from sttcbf_gym.evaluation import (
    BUILTIN_POLICIES,
    EpisodeRecord,
    EvaluationResult,
    compute_metrics,
    config_path,
    display_name,
    evaluate_policy,
    find_sb3_model,
    find_vecnormalize,
    format_table,
    result_config,
    write_report,
)
from sttcbf_gym.validation import check_keys

__all__ = [
    "Chunk",
    "EvalCell",
    "SweepConfig",
    "SweepResult",
    "TrainGrid",
    "TrainRun",
    "run_sweep",
]

#: prefix of a policy that names a training run of the same sweep (see :class:`TrainGrid`)
TRAINED_PREFIX = "trained:"
#: name prefix of the attempt-ledger actor of a Ray sweep
LEDGER_PREFIX = "sttcbf-sweep-ledger-"
#: files of a training run that evaluation needs (``load_sb3_policy`` reads them side by side)
_MODEL_FILES = ("model.zip", "vecnormalize.pkl", "config.json")


def _digest(obj: Any) -> str:
    return hashlib.sha256(jsonio.canonical_json(obj).encode()).hexdigest()[:20]


def _version() -> str:
    from sttcbf_gym import __version__

    return __version__


def _check_dict_list(name: str, value: Any) -> list[dict[str, Any]]:
    if not isinstance(value, list | tuple) or not value:
        raise ValueError(f"{name} must be a non-empty list of dicts, got {value!r}")
    for v in value:
        if not isinstance(v, Mapping):
            raise ValueError(f"{name} must be a list of dicts, got an element {v!r}")
    return [dict(v) for v in value]


def _check_str_list(name: str, value: Any) -> list[str]:
    if isinstance(value, str) or not isinstance(value, list | tuple) or not value:
        raise ValueError(f"{name} must be a non-empty list of strings, got {value!r}")
    for v in value:
        if not isinstance(v, str) or not v:
            raise ValueError(f"{name} must contain non-empty strings, got {v!r}")
    return list(value)


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


# ------------------------------------------------------------------------------------------
# the grid
# ------------------------------------------------------------------------------------------
@dataclass
class TrainGrid:
    """PPO runs of a sweep: ``variants`` (dicts of :class:`~sttcbf_gym.training.TrainConfig`
    fields) x ``seeds``, for every ``(env_id, env_kwargs)`` of the sweep.

    ``base`` holds the fields common to all runs (default: the ``--quick`` preset; progress
    bar and tensorboard are always off). Each run is evaluated on its own environment and
    appears in the table as ``PPO <variant options> seed <s>``.
    """

    seeds: list[int]
    variants: list[dict[str, Any]] = field(default_factory=lambda: [{}])
    base: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.seeds, list | tuple) or not self.seeds:
            raise ValueError(f"train.seeds must be a non-empty list of ints, got {self.seeds!r}")
        self.seeds = [_check_int("train.seeds[i]", s, 0) for s in self.seeds]
        self.variants = _check_dict_list("train.variants", self.variants)
        for v in self.variants:
            for k in ("env_id", "env_kwargs", "seed", "out"):
                if k in v:
                    raise ValueError(
                        f"train.variants set {k!r}; the sweep sets it (env from the grid, "
                        "seed from train.seeds, out from --out)"
                    )
        if self.base is not None and not isinstance(self.base, Mapping):
            raise ValueError(f"train.base must be a dict, got {self.base!r}")


@dataclass(frozen=True)
class TrainRun:
    """One PPO run: the :class:`~sttcbf_gym.training.TrainConfig` fields it trains with."""

    variant: dict[str, Any]
    options: dict[str, Any]

    def key(self) -> str:
        return _digest({"train": self.options, "version": _version()})

    @property
    def label(self) -> str:
        opts = "".join(f" {k}={v}" for k, v in self.variant.items())
        return f"PPO{opts} seed {self.options['seed']}"


@dataclass(frozen=True)
class EvalCell:
    """One row of the table: a policy on an env with a shield setting over a seed block."""

    env_id: str
    env_kwargs: dict[str, Any]
    policy: str
    shield: dict[str, Any]
    seed: int
    n_episodes: int
    intersample: int | None
    deterministic: bool
    label: str

    @property
    def shielded(self) -> bool:
        return bool(self.shield.get("shield", True))

    @property
    def shield_kwargs(self) -> dict[str, Any]:
        return {k: v for k, v in self.shield.items() if k != "shield"}

    def identity(self, policy_digest: str | None) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "policy": policy_digest or self.policy,
            "shield": self.shield,
            "intersample": self.intersample,
            "deterministic": self.deterministic,
            "version": _version(),
        }


@dataclass(frozen=True)
class Chunk:
    """Episodes ``seed, ..., seed + n_episodes - 1`` of one cell: one task, one stored file."""

    cell: int
    seed: int
    n_episodes: int

    def key(self, cell: EvalCell, policy_digest: str | None) -> str:
        return _digest(
            {**cell.identity(policy_digest), "seed": self.seed, "n_episodes": self.n_episodes}
        )


@dataclass
class SweepConfig:
    """The grid (see the module docstring). Loaded from JSON by :meth:`from_dict`.

    Args:
        env_ids: Gymnasium ids.
        env_kwargs: ``gym.make`` option sets, e.g. ``[{"random_layout": true}]``.
        policies: built-in names (:data:`~sttcbf_gym.evaluation.BUILTIN_POLICIES`) and paths
            of SB3 zips (``config.json``/``vecnormalize.pkl`` beside them are used).
        shields: shield settings, each ``{"shield": bool, **STTCBFShield options}``.
        seeds: first reset seed of each seed block (``"spec seeds"``; with random layouts
            each seed is a different spec).
        episodes: episodes per cell (per seed block).
        chunk_episodes: episodes per task; fixes the chunking, so it is part of the config.
        intersample, deterministic, confidence: as :func:`~sttcbf_gym.evaluation.evaluate_policy`.
        train: optional :class:`TrainGrid`.
    """

    env_ids: list[str] = field(default_factory=lambda: ["OmniRobotPTRAS-v0"])
    env_kwargs: list[dict[str, Any]] = field(default_factory=lambda: [{}])
    policies: list[str] = field(default_factory=lambda: ["zero"])
    shields: list[dict[str, Any]] = field(default_factory=lambda: [{"shield": True}])
    seeds: list[int] = field(default_factory=lambda: [10_000])
    episodes: int = 100
    chunk_episodes: int = 50
    intersample: int | None = None
    deterministic: bool = True
    confidence: float = 0.95
    train: TrainGrid | None = None

    def __post_init__(self) -> None:
        self.env_ids = _check_str_list("env_ids", self.env_ids)
        self.env_kwargs = _check_dict_list("env_kwargs", self.env_kwargs)
        self.policies = list(self.policies or [])
        for p in self.policies:
            if not isinstance(p, str) or not p:
                raise ValueError(f"policies must contain non-empty strings, got {p!r}")
            if p.startswith(TRAINED_PREFIX):
                raise ValueError(f"policy {p!r}: trained policies come from the train section")
        if not self.policies and self.train is None:
            raise ValueError("the sweep has no policy: give policies or a train section")
        self.shields = _check_dict_list("shields", self.shields)
        for s in self.shields:
            if not isinstance(s.get("shield", True), bool):
                raise ValueError(f"shields: 'shield' must be true or false, got {s!r}")
        if not isinstance(self.seeds, list | tuple) or not self.seeds:
            raise ValueError(f"seeds must be a non-empty list of ints, got {self.seeds!r}")
        self.seeds = [_check_int("seeds[i]", s, 0) for s in self.seeds]
        _check_int("episodes", self.episodes, 1)
        _check_int("chunk_episodes", self.chunk_episodes, 1)
        if self.intersample is not None:
            _check_int("intersample", self.intersample, 0)
        if not isinstance(self.deterministic, bool):
            raise ValueError(f"deterministic must be true or false, got {self.deterministic!r}")
        if not (isinstance(self.confidence, float) and 0.0 < self.confidence < 1.0):
            raise ValueError(f"confidence must be a float in (0, 1), got {self.confidence!r}")
        if isinstance(self.train, Mapping):
            check_keys("train section key", self.train, [f.name for f in fields(TrainGrid)])
            self.train = TrainGrid(**dict(self.train))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SweepConfig:
        """The grid of a sweep JSON file; an unknown key (here or in its ``train`` section) is a
        ``ValueError`` naming the nearest valid key and all of them."""
        check_keys("sweep config key", d, [f.name for f in fields(cls)])
        return cls(**dict(d))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    # -- expansion ------------------------------------------------------------------------
    def train_runs(self) -> list[tuple[str, dict[str, Any], TrainRun]]:
        """``(env_id, env_kwargs, run)`` for every training run, in grid order."""
        if self.train is None:
            return []
        from sttcbf_gym.training import QUICK_PRESET

        base = dict(self.train.base) if self.train.base is not None else dict(QUICK_PRESET)
        base.update(progress_bar=False, tensorboard=False, verbose=0)
        runs = []
        for env_id, kw in itertools.product(self.env_ids, self.env_kwargs):
            for variant in self.train.variants:
                for s in self.train.seeds:
                    opts = {**base, **variant, "env_id": env_id, "env_kwargs": kw, "seed": s}
                    runs.append((env_id, kw, TrainRun(variant, opts)))
        return runs

    def cells(self) -> list[EvalCell]:
        """Every evaluation cell, in grid order (the row order of the table)."""
        trained = self.train_runs()
        many_envs = len(self.env_ids) > 1
        many_kw = len(self.env_kwargs) > 1
        cells = []
        for env_id, kw in itertools.product(self.env_ids, self.env_kwargs):
            policies = list(self.policies) + [
                f"{TRAINED_PREFIX}{run.key()}" for e, k, run in trained if e == env_id and k == kw
            ]
            labels = {f"{TRAINED_PREFIX}{run.key()}": run.label for _, _, run in trained}
            for pol, sh, seed in itertools.product(policies, self.shields, self.seeds):
                parts = [labels.get(pol, display_name(pol))]
                opts = {k: v for k, v in sh.items() if k != "shield"}
                # the table adds [shield] / [no shield] itself
                if sh.get("shield", True) and opts:
                    parts.append("shield(" + ", ".join(f"{k}={v}" for k, v in opts.items()) + ")")
                if many_envs:
                    parts.append(env_id)
                if many_kw and kw:
                    parts.append(jsonio.canonical_json(kw))
                if len(self.seeds) > 1:
                    parts.append(f"seeds {seed}+")
                cells.append(
                    EvalCell(
                        env_id=env_id,
                        env_kwargs=kw,
                        policy=pol,
                        shield=sh,
                        seed=seed,
                        n_episodes=self.episodes,
                        intersample=self.intersample,
                        deterministic=self.deterministic,
                        label=" | ".join(parts),
                    )
                )
        return cells

    def chunks(self, cells: Sequence[EvalCell]) -> list[Chunk]:
        out = []
        for ci, cell in enumerate(cells):
            for start in range(0, cell.n_episodes, self.chunk_episodes):
                n = min(self.chunk_episodes, cell.n_episodes - start)
                out.append(Chunk(ci, cell.seed + start, n))
        return out


# ------------------------------------------------------------------------------------------
# work items (run in a Ray worker or in-process; no Ray import here)
# ------------------------------------------------------------------------------------------
_MATERIALIZED: dict[str, Path] = {}


def _materialize(blob: Mapping[str, bytes], digest: str) -> Path:
    """Write a shipped model folder once per process; returns the ``model.zip`` path."""
    if digest not in _MATERIALIZED:
        d = Path(tempfile.mkdtemp(prefix=f"sttcbf-model-{digest[:8]}-"))
        for name, data in blob.items():
            (d / name).write_bytes(data)
        _MATERIALIZED[digest] = d / "model.zip"
    return _MATERIALIZED[digest]


def eval_chunk(
    cell: EvalCell,
    chunk: Chunk,
    key: str,
    model: Mapping[str, bytes] | None = None,
    model_digest: str | None = None,
) -> dict[str, Any]:
    """Evaluate one chunk; returns the JSON-ready record stored as ``chunks/<key>.json``."""
    policy: str = cell.policy
    if model is not None:
        policy = str(_materialize(model, model_digest or key))
    res = evaluate_policy(
        policy,
        cell.env_id,
        n_episodes=chunk.n_episodes,
        seed=chunk.seed,
        shield=cell.shielded,
        shield_kwargs=cell.shield_kwargs,
        env_kwargs=cell.env_kwargs,
        deterministic=cell.deterministic,
        intersample=cell.intersample,
        keep_trajectories=0,
        name=cell.label,
    )
    return {
        "key": key,
        "cell": cell.label,
        "seed": chunk.seed,
        "n_episodes": chunk.n_episodes,
        # asdict, not to_dict: the store keeps inf (e.g. min_clearance without obstacles)
        "episodes": [asdict(e) for e in res.episodes],
        "intersample": res.config["intersample"],
        "wall_time": res.wall_time,
        "pid": os.getpid(),
    }


def train_run(run: TrainRun, key: str) -> dict[str, bytes]:
    """Train one PPO run in a scratch folder; returns the files evaluation needs."""
    from sttcbf_gym.training import TrainConfig, train

    with tempfile.TemporaryDirectory(prefix="sttcbf-train-") as d:
        cfg = TrainConfig.from_dict({**run.options, "out": d})
        train(cfg)
        out = {name: (Path(d) / name).read_bytes() for name in _MODEL_FILES}
        out["training_summary.json"] = (Path(d) / "training_summary.json").read_bytes()
    return out


# ------------------------------------------------------------------------------------------
# executors
# ------------------------------------------------------------------------------------------
@dataclass
class _Job:
    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    on_done: Callable[[Any], None]
    what: str


class _SerialExecutor:
    name = "serial"
    workers = 1

    def attempts(self) -> dict[str, int]:
        return {}

    def run(self, jobs: Sequence[_Job], failures: list[dict[str, Any]]) -> None:
        for job in jobs:
            try:
                job.on_done(job.fn(*job.args))
            except Exception as exc:
                failures.append({"key": job.key, "what": job.what, "error": repr(exc)})

    def close(self) -> None:
        pass


class _RayExecutor:
    """Ray tasks with ``max_retries`` (worker/node death) and an attempt ledger actor."""

    name = "ray"

    def __init__(self, address: str | None, workers: int | None, max_retries: int) -> None:
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ImportError("Ray sweeps need the 'ray' extra: pip install -e '.[ray]'") from exc
        self.ray = ray
        self.max_retries = max_retries
        self._owns = not ray.is_initialized()
        if self._owns:
            if address is None:
                # workers print nothing useful; errors come back as exceptions
                ray.init(
                    num_cpus=workers or os.cpu_count() or 1,
                    include_dashboard=False,
                    logging_level="WARNING",
                    log_to_driver=False,
                )
            else:
                ray.init(address=address, logging_level="WARNING")
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = min(workers, cpus) if workers else cpus
        # named, so that tools (and the worker-death test) can ask which workers are busy
        self.ledger = (
            ray.remote(_AttemptLedger)
            .options(num_cpus=0, name=f"{LEDGER_PREFIX}{uuid.uuid4().hex[:12]}")
            .remote()
        )

    def attempts(self) -> dict[str, int]:
        return dict(self.ray.get(self.ledger.counts.remote()))

    def run(self, jobs: Sequence[_Job], failures: list[dict[str, Any]]) -> None:
        ray = self.ray
        task = ray.remote(_ledgered).options(
            num_cpus=1, max_retries=self.max_retries, retry_exceptions=False
        )
        pending = list(jobs)[::-1]
        in_flight: dict[Any, _Job] = {}
        # two tasks per worker keep every worker busy while the driver stores a result
        limit = 2 * self.workers
        while pending or in_flight:
            while pending and len(in_flight) < limit:
                job = pending.pop()
                ref = task.remote(self.ledger, job.key, job.fn, *job.args)
                in_flight[ref] = job
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                job = in_flight.pop(ref)
                try:
                    value = ray.get(ref)
                except Exception as exc:  # task error, or retries exhausted
                    failures.append({"key": job.key, "what": job.what, "error": repr(exc)})
                    continue
                job.on_done(value)

    def close(self) -> None:
        if self._owns:
            self.ray.shutdown()


class _AttemptLedger:
    """Counts task starts per key (a Ray actor): a count > 1 means Ray re-ran the task.

    A worker killed before it reached :func:`_ledgered` is not counted (Ray still re-runs
    its task); every attempt that started work is.
    """

    def __init__(self) -> None:
        self._counts: dict[str, int] = {}
        self._running: dict[int, str] = {}

    def start(self, key: str, pid: int) -> None:
        self._counts[key] = self._counts.get(key, 0) + 1
        self._running[pid] = key

    def finish(self, key: str, pid: int) -> None:
        if self._running.get(pid) == key:
            del self._running[pid]

    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def running(self) -> dict[int, str]:
        """Worker pid -> key of the work item it is running now."""
        return dict(self._running)


def _ledgered(ledger: Any, key: str, fn: Callable[..., Any], *args: Any) -> Any:
    """The Ray task: ``fn(*args)``, reported to the attempt ledger before and after."""
    import ray

    pid = os.getpid()
    ray.get(ledger.start.remote(key, pid))
    out = fn(*args)
    ray.get(ledger.finish.remote(key, pid))
    return out


# ------------------------------------------------------------------------------------------
# the driver
# ------------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """What :func:`run_sweep` returns; ``results`` is the table (one row per complete cell)."""

    results: list[EvaluationResult]
    summary: dict[str, Any]
    out_dir: Path

    @property
    def complete(self) -> bool:
        return not self.summary["failures"] and not self.summary["missing_cells"]


def _policy_files(policy: str) -> dict[str, bytes]:
    """The model zip of ``policy`` and its ``config.json``/``vecnormalize.pkl`` siblings."""
    p = find_sb3_model(policy)
    files = {"model.zip": p.read_bytes()}
    vn = find_vecnormalize(p)
    if vn is not None:
        files["vecnormalize.pkl"] = vn.read_bytes()
    cfg = config_path(p)
    if cfg is not None:
        files["config.json"] = cfg.read_bytes()
    return files


def _files_digest(files: Mapping[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    return h.hexdigest()[:20]


def _load_run(folder: Path) -> dict[str, bytes] | None:
    if all((folder / n).is_file() for n in _MODEL_FILES):
        return {n: (folder / n).read_bytes() for n in _MODEL_FILES}
    return None


def run_sweep(
    config: SweepConfig,
    out_dir: str | os.PathLike[str],
    *,
    executor: str = "ray",
    address: str | None = None,
    workers: int | None = None,
    max_retries: int = 3,
    resume: bool = True,
    plots: bool = False,
    log: Callable[[str], None] | None = print,
) -> SweepResult:
    """Run (or resume) a sweep and write its table into ``out_dir``.

    Args:
        config: the grid.
        executor: ``"ray"`` (tasks on a Ray cluster) or ``"serial"`` (this process, no Ray).
        address: Ray cluster address (``"auto"``, ``"ray://host:10001"``, ...); ``None`` starts
            a local Ray instance with ``workers`` CPUs.
        workers: Ray tasks at a time (default: the cluster's CPUs).
        max_retries: Ray re-runs of a task whose worker died.
        resume: reuse stored chunks and trained models (``False``: redo everything).
        plots: also write ``satisfaction.png``.
        log: progress lines (``None``: silent).
    """
    _check_run_options(executor, address, workers, max_retries)
    say = log or (lambda _msg: None)
    out, t0 = Path(out_dir), time.perf_counter()
    cells = config.cells()
    chunks = config.chunks(cells)
    # policies given as files: shipped to the workers as bytes, keyed by their digest
    # (read before the store is created: an unknown policy leaves no folder behind)
    store = _Store(out, resume, say)
    for pol in config.policies:
        if pol not in BUILTIN_POLICIES:
            store.add_model(pol, _policy_files(pol))
    store.chunk_dir.mkdir(parents=True, exist_ok=True)
    ex = _make_executor(executor, address, workers, max_retries)
    failures: list[dict[str, Any]] = []
    try:
        jobs = _train_jobs(config, store)
        if jobs:
            say(f"training {len(jobs)} PPO runs on {ex.name} ({ex.workers} workers)")
            ex.run(jobs, failures)
        progress = _ChunkProgress(say)
        keys, jobs = _eval_jobs(cells, chunks, store, ex, progress)
        n_eval = sum(ch.n_episodes for ch, k in zip(chunks, keys, strict=True) if k is not None)
        say(
            f"{len(cells)} cells, {len(chunks)} chunks ({store.reused['chunks']} stored), "
            f"{n_eval} episodes; running {len(jobs)} chunks on {ex.name} ({ex.workers} workers)"
        )
        progress.start(len(jobs))
        ex.run(jobs, failures)
        eval_wall = time.perf_counter() - progress.t_start
        attempts = ex.attempts()
        n_workers = ex.workers
    finally:
        ex.close()

    results, missing = _gather(config, cells, chunks, keys, store.chunk_dir)
    summary = {
        "executor": executor,
        "address": address,
        "workers": n_workers,
        "config": config.to_dict(),
        "cells": _cell_keys(cells, chunks, keys),
        "chunks": len(chunks),
        "chunks_run": len(jobs),
        "reused": store.reused,
        "episodes": n_eval,
        "eval_wall_time": eval_wall,
        "wall_time": time.perf_counter() - t0,
        "attempts_total": sum(attempts.values()),
        "retried": {k: n for k, n in attempts.items() if n > 1},
        "failures": failures,
        "missing_cells": missing,
    }
    _write_table(out, results, summary, plots)
    _report(results, summary, say)
    return SweepResult(results, summary, out)


def _check_run_options(
    executor: str, address: str | None, workers: int | None, max_retries: int
) -> None:
    if executor not in ("ray", "serial"):
        raise ValueError(f"executor must be 'ray' or 'serial', got {executor!r}")
    if workers is not None:
        _check_int("workers", workers, 1)
    _check_int("max_retries", max_retries, 0)
    if executor == "serial" and address is not None:
        raise ValueError("address is a Ray cluster address; it needs executor='ray'")


def _make_executor(
    executor: str, address: str | None, workers: int | None, max_retries: int
) -> _SerialExecutor | _RayExecutor:
    if executor == "serial":
        return _SerialExecutor()
    return _RayExecutor(address, workers, max_retries)


class _Store:
    """The sweep's folder of stored results (``chunks/``, ``train/``) and the models the
    evaluation chunks need (file policies and trained runs), keyed by policy name."""

    def __init__(self, out: Path, resume: bool, say: Callable[[str], None]) -> None:
        self.chunk_dir, self.train_dir = out / "chunks", out / "train"
        self.resume, self.say = resume, say
        self.models: dict[str, dict[str, bytes]] = {}
        self.digests: dict[str, str] = {}
        self.reused = {"train": 0, "chunks": 0}

    def add_model(self, pol: str, files: dict[str, bytes]) -> None:
        self.models[pol], self.digests[pol] = files, _files_digest(files)

    def store_run(self, pol: str, folder: Path, files: dict[str, bytes]) -> None:
        """Keep the files of a finished training run (on disk and as the policy ``pol``)."""
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in files.items():
            jsonio.write_bytes_atomic(folder / name, data)
        self.add_model(pol, {n: files[n] for n in _MODEL_FILES})
        self.say(f"trained {pol} -> {folder}")


class _ChunkProgress:
    """A progress line per tenth of the evaluation chunks."""

    def __init__(self, say: Callable[[str], None]) -> None:
        self.say = say
        self.n_jobs, self.done, self.every = 0, 0, 1
        self.t_start = time.perf_counter()

    def start(self, n_jobs: int) -> None:
        self.n_jobs, self.done, self.every = n_jobs, 0, max(1, n_jobs // 10)
        self.t_start = time.perf_counter()

    def tick(self) -> None:
        self.done += 1
        if self.done % self.every == 0 or self.done == self.n_jobs:
            elapsed = time.perf_counter() - self.t_start
            self.say(f"  {self.done}/{self.n_jobs} chunks, {elapsed:.1f} s")


def _train_jobs(config: SweepConfig, store: _Store) -> list[_Job]:
    """A job per training run of the grid that is not stored yet (stored ones are loaded)."""
    jobs = []
    for _, _, run in config.train_runs():
        key = run.key()
        folder = store.train_dir / key
        pol = f"{TRAINED_PREFIX}{key}"
        stored = _load_run(folder) if store.resume else None
        if stored is not None:
            store.add_model(pol, stored)
            store.reused["train"] += 1
            continue

        def on_done(files: dict[str, bytes], folder: Path = folder, pol: str = pol) -> None:
            store.store_run(pol, folder, files)

        jobs.append(_Job(key, train_run, (run, key), on_done, f"train {run.label}"))
    return jobs


def _eval_jobs(
    cells: Sequence[EvalCell],
    chunks: Sequence[Chunk],
    store: _Store,
    ex: _SerialExecutor | _RayExecutor,
    progress: _ChunkProgress,
) -> tuple[list[str | None], list[_Job]]:
    """The key of every chunk (``None`` when its trained policy is missing) and a job per
    chunk that is not stored yet."""
    keys: list[str | None] = []
    refs: dict[str, Any] = {}
    jobs = []
    for ch in chunks:
        cell = cells[ch.cell]
        if cell.policy not in BUILTIN_POLICIES and cell.policy not in store.digests:
            keys.append(None)  # its training run failed (reported above)
            continue
        digest = store.digests.get(cell.policy)
        key = ch.key(cell, digest)
        keys.append(key)
        path = store.chunk_dir / f"{key}.json"
        if store.resume and path.is_file():
            store.reused["chunks"] += 1
            continue
        model = store.models.get(cell.policy)
        if model is not None and isinstance(ex, _RayExecutor):
            # one copy of the model in the object store, shared by all its chunks
            if cell.policy not in refs:
                refs[cell.policy] = ex.ray.put(model)
            model = refs[cell.policy]

        def on_done(rec: dict[str, Any], path: Path = path) -> None:
            # Python's JSON round-trips floats exactly, inf included
            jsonio.write_json(path, rec, nonfinite="keep")
            progress.tick()

        what = f"{cell.label}: seeds {ch.seed}..{ch.seed + ch.n_episodes - 1}"
        jobs.append(_Job(key, eval_chunk, (cell, ch, key, model, digest), on_done, what))
    return keys, jobs


def _cell_keys(
    cells: Sequence[EvalCell], chunks: Sequence[Chunk], keys: Sequence[str | None]
) -> list[dict[str, Any]]:
    return [
        {"label": c.label, "keys": [k for ch, k in zip(chunks, keys, strict=True) if ch.cell == i]}
        for i, c in enumerate(cells)
    ]


def _write_table(
    out: Path, results: Sequence[EvaluationResult], summary: dict[str, Any], plots: bool
) -> None:
    from sttcbf_gym.cli import staged_output

    # the table files replace those of an earlier run together, once all are written
    with staged_output(out, merge=True) as stage:
        write_report(results, stage, plots=plots)
        jsonio.write_json(stage / "sweep.json", summary, indent=2, nonfinite="keep", default=str)


def _report(
    results: Sequence[EvaluationResult], summary: Mapping[str, Any], say: Callable[[str], None]
) -> None:
    """The table, the re-run chunks and the failures, as progress lines."""
    if results:
        say(format_table(results))
    if retried := summary["retried"]:
        say(f"{len(retried)} chunks were re-run after a worker died: {sorted(retried)}")
    for f in summary["failures"]:
        say(f"FAILED {f['what']}: {f['error']}")


def _gather(
    config: SweepConfig,
    cells: Sequence[EvalCell],
    chunks: Sequence[Chunk],
    keys: Sequence[str | None],
    chunk_dir: Path,
) -> tuple[list[EvaluationResult], list[str]]:
    """One :class:`EvaluationResult` per cell whose chunks are all stored (seed order)."""
    by_cell: dict[int, list[tuple[Chunk, str | None]]] = {}
    for ch, key in zip(chunks, keys, strict=True):
        by_cell.setdefault(ch.cell, []).append((ch, key))
    results, missing = [], []
    for ci, cell in enumerate(cells):
        recs = []
        for _ch, key in sorted(by_cell.get(ci, []), key=lambda t: t[0].seed):
            path = chunk_dir / f"{key}.json" if key is not None else None
            if path is None or not path.is_file():
                break
            recs.append(json.loads(path.read_text()))
        else:
            results.append(_cell_result(config, cell, recs))
            continue
        missing.append(cell.label)
    return results, missing


def _cell_result(
    config: SweepConfig, cell: EvalCell, recs: Iterable[dict[str, Any]]
) -> EvaluationResult:
    recs = list(recs)
    episodes = [EpisodeRecord(**e) for r in recs for e in r["episodes"]]
    wall = math.fsum(r["wall_time"] for r in recs)
    policy = cell.policy if not cell.policy.startswith(TRAINED_PREFIX) else cell.label
    return EvaluationResult(
        name=cell.label,
        env_id=cell.env_id,
        shielded=cell.shielded,
        metrics=compute_metrics(episodes, config.confidence),
        episodes=episodes,
        config=result_config(
            policy,
            cell.env_id,
            cell.n_episodes,
            cell.seed,
            cell.shielded,
            cell.shield_kwargs,
            cell.env_kwargs,
            cell.deterministic,
            recs[0]["intersample"] if recs else cell.intersample,
            config.confidence,
        ),
        wall_time=wall,
    )


# ------------------------------------------------------------------------------------------
# command line (scripts/sweep.py)
# ------------------------------------------------------------------------------------------
def _parser() -> Any:
    """The argument parser of ``scripts/sweep.py``."""
    from sttcbf_gym.cli import ArgumentParser

    ap = ArgumentParser(
        description="Evaluation (and PPO training) sweeps over envs, specs, policies, shield "
        "settings and seeds, as Ray tasks (local Ray by default, --address for a cluster) or "
        "serially. Resumable: finished chunks in --out are not redone. Every env, option set, "
        "spec and policy of the grid is checked before the first task starts.",
    )
    ap.add_argument("--config", help="JSON file with the grid (SweepConfig fields)")
    ap.add_argument("--env", action="append", help="env id; repeatable")
    ap.add_argument(
        "--env-kwargs",
        action="append",
        help="JSON dict of gym.make options; repeatable (one option set each)",
    )
    ap.add_argument(
        "--spec",
        action="append",
        metavar="FILE.json",
        help="custom task spec (Spec.to_dict JSON); repeatable: every option set is run with "
        "every spec",
    )
    ap.add_argument(
        "--random-specs",
        action="store_true",
        help="shorthand for --env-kwargs '{\"random_layout\": true}'",
    )
    ap.add_argument("--policy", action="append", help="built-in or SB3 zip; repeatable")
    ap.add_argument("--shield", choices=("on", "off", "both"), default=None)
    ap.add_argument(
        "--shield-kwargs",
        action="append",
        help="JSON dict of STTCBFShield options; repeatable (one setting each)",
    )
    ap.add_argument(
        "--seed", type=int, action="append", help="first seed of a seed block; repeatable"
    )
    ap.add_argument("--episodes", type=int, help="episodes per cell")
    ap.add_argument("--chunk", type=int, help="episodes per task")
    ap.add_argument("--train-seeds", type=int, nargs="+", help="train PPO with these seeds")
    ap.add_argument("--train-timesteps", type=int, help="timesteps of each PPO run")
    ap.add_argument(
        "--out",
        default="runs/sweep",
        help="sweep folder (default runs/sweep): a resumable store, so finished chunks stay in "
        "it when a run fails and a rerun does only the missing ones; the table files are "
        "replaced only when a run ends. A non-empty folder that is not a sweep's is refused.",
    )
    ap.add_argument("--serial", action="store_true", help="run in this process, without Ray")
    ap.add_argument("--address", help="connect to this Ray cluster (default: start a local Ray)")
    ap.add_argument("--workers", type=int, help="tasks at a time (default: all CPUs)")
    ap.add_argument("--max-retries", type=int, default=3)
    ap.add_argument("--fresh", action="store_true", help="ignore stored results in --out")
    ap.add_argument("--plots", action="store_true")
    return ap


def _cli_config(args: Any) -> SweepConfig:
    """The grid of ``--config`` and the flags (UsageError for a bad file or value)."""
    from sttcbf_gym import cli

    d: Any = cli.read_json_file(args.config, "--config") if args.config else {}
    if not isinstance(d, dict):
        raise cli.UsageError(f"--config {args.config!r}: must hold a JSON object (SweepConfig)")
    if args.env:
        d["env_ids"] = args.env
    kws = [cli.mapping_arg(s, "--env-kwargs") for s in args.env_kwargs or []]
    if args.random_specs:
        kws.append({"random_layout": True})
    if args.spec:
        specs = [cli.read_spec_file(f) for f in args.spec]
        base = kws or list(d.get("env_kwargs") or [{}])
        kws = [{**dict(k), "spec": sp} for k in base for sp in specs]
    if kws:
        d["env_kwargs"] = kws
    if args.policy:
        d["policies"] = args.policy
    if args.shield is not None or args.shield_kwargs:
        sks = [cli.mapping_arg(s, "--shield-kwargs") for s in args.shield_kwargs or ["{}"]]
        on = [{"shield": True, **sk} for sk in sks]
        mode = args.shield or "on"
        d["shields"] = (on if mode != "off" else []) + ([{"shield": False}] if mode != "on" else [])
    if args.seed:
        d["seeds"] = args.seed
    if args.episodes is not None:
        d["episodes"] = args.episodes
    if args.chunk is not None:
        d["chunk_episodes"] = args.chunk
    if args.train_seeds:
        train = dict(d.get("train") or {})
        train["seeds"] = args.train_seeds
        if args.train_timesteps:
            from sttcbf_gym.training import QUICK_PRESET

            train["base"] = {
                **(train.get("base") or QUICK_PRESET),
                "timesteps": args.train_timesteps,
            }
        d["train"] = train
        if "policies" not in d:
            d["policies"] = []
    with cli.validating(f"--config {args.config!r}" if args.config else None):
        return SweepConfig.from_dict(d)


def check_config(config: SweepConfig) -> None:
    """Build every (env, option set, shield setting) of the grid once and set up every
    policy on it (SB3 models checked against the env's spaces), and check the training
    options: a bad grid raises here (the error names the cell) before any task runs."""
    import gymnasium as gym

    from sttcbf_gym.evaluation import find_sb3_model, make_eval_env, plan_evaluation
    from sttcbf_gym.training import TrainConfig

    for env_id in config.env_ids:
        if env_id not in gym.registry:
            raise gym.error.UnregisteredEnv(f"env id {env_id!r} is not registered")
    for pol in config.policies:
        if pol not in BUILTIN_POLICIES:
            find_sb3_model(pol)
    for _, _, run in config.train_runs():
        TrainConfig.from_dict({**run.options, "out": "unused"})
    for env_id, kw in itertools.product(config.env_ids, config.env_kwargs):
        for sh in config.shields:
            kw_text, sh_text = jsonio.canonical_json(kw), jsonio.canonical_json(sh)
            where = f"{env_id}, env_kwargs {kw_text}, shield {sh_text}"
            try:
                opts = {k: v for k, v in sh.items() if k != "shield"}
                on = bool(sh.get("shield", True))
                env = make_eval_env(env_id, on, opts, kw)
                try:
                    for pol in config.policies:
                        plan_evaluation(
                            pol, env_id, n_episodes=1, seed=config.seeds[0], shield=on,
                            shield_kwargs=opts, env_kwargs=kw, intersample=config.intersample,
                            deterministic=config.deterministic, env=env,
                        )  # fmt: skip
                finally:
                    env.close()
            except (ValueError, TypeError, gym.error.Error) as exc:
                raise ValueError(f"{where}: {exc}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    """``scripts/sweep.py``: build the grid from ``--config`` and/or flags, check it, run,
    report (exit 1 if a chunk failed)."""
    from sttcbf_gym import cli

    args = _parser().parse_args(argv)
    config = _cli_config(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise cli.UsageError(f"--out {args.out!r} is a file; give a folder")
    if out.is_dir() and any(out.iterdir()):
        if not ((out / "chunks").is_dir() or (out / "sweep.json").is_file()):
            raise cli.UsageError(
                f"--out {args.out!r} is not empty and holds no sweep (no chunks/ or sweep.json);"
                " choose another --out"
            )
    with cli.validating():
        if args.spec:
            for env_id in config.env_ids:
                cli.check_spec_option(env_id)
        for name in ("workers", "max_retries"):
            v = getattr(args, name)
            if v is not None and v < (0 if name == "max_retries" else 1):
                raise ValueError(f"--{name.replace('_', '-')} must be >= "
                                 f"{0 if name == 'max_retries' else 1}, got {v}")  # fmt: skip
        if args.serial and args.address:
            raise ValueError("--address joins a Ray cluster; it cannot be combined with --serial")
        check_config(config)
    res = run_sweep(
        config,
        args.out,
        executor="serial" if args.serial else "ray",
        address=args.address,
        workers=args.workers,
        max_retries=args.max_retries,
        resume=not args.fresh,
        plots=args.plots,
    )
    s = res.summary
    print(
        f"{s['episodes']} episodes in {len(res.results)} cells; "
        f"evaluation {s['eval_wall_time']:.1f} s on {s['executor']} ({s['workers']} workers), "
        f"total {s['wall_time']:.1f} s; "
        f"{s['chunks_run']} chunks run, {s['reused']['chunks']} reused; results in {res.out_dir}"
    )
    return 0 if res.complete else 1
