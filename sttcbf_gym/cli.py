"""What the command-line tools in ``scripts/`` share: errors, ``--debug``, outputs, progress.

Every script is ``sys.exit(run_main(main))`` over a ``main(argv)`` of the package
(:func:`sttcbf_gym.training.main`, :func:`sttcbf_gym.evaluation.main`, ...), and every ``main``

1. parses its arguments with :class:`ArgumentParser` (one-line errors, ``--debug``),
2. checks everything it was given *before* any training or evaluation starts: values, files,
   env ids, env and shield options (by building the environment once), policies (built-in
   names or SB3 models whose spaces fit the environment) and ``--out``. Errors raised while
   checking are turned into :class:`UsageError` by :func:`validating`,
3. runs, writing into :func:`staged_output` (a temporary folder next to ``--out``, moved into
   place only when the run succeeded).

Exit codes of :func:`run_main`: 0 success; 1 a failed run or an internal error (with its
traceback: a bug to report); 2 a usage error (one line on stderr saying what is wrong and what
is valid; ``--debug`` adds the traceback); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import shutil
import sys
import tempfile
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

from sttcbf_gym.jsonio import current_umask, write_text_atomic
from sttcbf_gym.spec import Spec, SpecError
from sttcbf_gym.validation import did_you_mean

__all__ = [
    "EXIT_INTERRUPTED",
    "EXIT_USAGE",
    "ArgumentParser",
    "UsageError",
    "check_env_id",
    "check_output_dir",
    "check_spec_option",
    "episode_progress",
    "mapping_arg",
    "read_json_file",
    "read_spec_file",
    "run_main",
    "staged_output",
    "validating",
    "write_text_atomic",
]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UsageError(ValueError):
    """A mistake in the command line or in a file it names (reported in one line, exit 2)."""


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (its type name if it has none)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


# ------------------------------------------------------------------------------------------
# arguments
# ------------------------------------------------------------------------------------------
class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one-line :class:`UsageError` s (not a
    usage block and ``SystemExit``), that names the closest option of a misspelt one, and that
    has ``--debug`` (read by :func:`run_main`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault(
            "epilog",
            "Exit codes: 0 success, 1 failed run or internal error (with traceback), "
            "2 usage error (one line; --debug shows the traceback), 130 interrupted.",
        )
        super().__init__(*args, **kwargs)
        self.add_argument(
            "--debug", action="store_true", help="show the traceback of a usage error too"
        )

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see --help)")

    def parse_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> argparse.Namespace:
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            flag = extras[0].split("=", 1)[0]
            options = [o for a in self._actions for o in a.option_strings]
            hint = did_you_mean(flag, options) if flag.startswith("-") else ""
            raise UsageError(f"unrecognized argument {extras[0]!r}{hint} (see --help)")
        return ns


def run_main(
    main: Callable[[list[str]], int | None],
    argv: Sequence[str] | None = None,
    prog: str | None = None,
) -> int:
    """Run ``main(argv)`` and map its outcome to an exit code (module docstring).

    :class:`UsageError` and :class:`~sttcbf_gym.spec.SpecError` (a spec that is malformed or
    has no tube) are usage errors; any other exception propagates with its traceback.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    own = args[: args.index("--")] if "--" in args else args
    debug = "--debug" in own
    name = prog or Path(sys.argv[0]).name
    try:
        return int(main(args) or 0)
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (UsageError, SpecError) as exc:
        if debug:
            traceback.print_exc()
        print(f"{name}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE


@contextlib.contextmanager
def validating(what: str | None = None) -> Iterator[None]:
    """Checks of user input: their ``ValueError``, ``TypeError``, ``OSError`` and Gymnasium
    errors become a :class:`UsageError` (prefixed with ``what``, e.g. ``"--env-kwargs"``)."""
    import gymnasium as gym

    try:
        yield
    except UsageError:
        raise
    except (ValueError, TypeError, OSError, gym.error.Error) as exc:
        msg = one_line(exc)
        raise UsageError(f"{what}: {msg}" if what else msg) from exc


def read_json_file(path: str | os.PathLike[str], what: str) -> Any:
    """Parsed JSON of ``path``; a missing, unreadable or malformed file is a UsageError."""
    p = Path(path)
    if not p.is_file():
        raise UsageError(f"{what} {str(path)!r}: no such file")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise UsageError(
            f"{what} {str(path)!r}: not valid JSON ({exc.msg} at line {exc.lineno} "
            f"column {exc.colno})"
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{what} {str(path)!r}: cannot read it ({one_line(exc)})") from exc


def read_spec_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The spec of a JSON file (:meth:`Spec.to_dict` form, checked by :meth:`Spec.from_dict`)
    for ``gym.make(..., spec=...)``; a bad file is a UsageError naming it."""
    d = read_json_file(path, "--spec")
    if not isinstance(d, dict):
        raise UsageError(
            f"--spec {str(path)!r}: must hold a JSON object with keys X, windows, unsafe, "
            f"got {type(d).__name__}"
        )
    with validating(f"--spec {str(path)!r}"):
        return Spec.from_dict(d).to_dict()


# ------------------------------------------------------------------------------------------
# environments
# ------------------------------------------------------------------------------------------
def check_env_id(env_id: str) -> None:
    """UsageError unless ``env_id`` is registered (naming the closest id and ours)."""
    import gymnasium as gym

    if env_id in gym.registry:
        return
    ours = sorted(
        k for k, s in gym.registry.items() if str(s.entry_point).startswith("sttcbf_gym")
    )
    raise UsageError(
        f"unknown env id {env_id!r}{did_you_mean(env_id, gym.registry)} "
        f"(this package registers {', '.join(ours)})"
    )


def check_spec_option(env_id: str) -> None:
    """UsageError unless the environment ``env_id`` takes a ``spec=`` option."""
    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    check_env_id(env_id)
    entry = gym.spec(env_id).entry_point
    creator = load_env_creator(entry) if isinstance(entry, str) else entry
    params = inspect.signature(creator).parameters
    if "spec" not in params:
        takers = sorted(
            k
            for k, s in gym.registry.items()
            if str(s.entry_point).startswith("sttcbf_gym")
            and "spec" in inspect.signature(load_env_creator(str(s.entry_point))).parameters
        )
        raise UsageError(
            f"--spec: {env_id} takes no spec= option (its task is set by its own options); "
            f"environments that take one: {', '.join(takers)}"
        )


# ------------------------------------------------------------------------------------------
# outputs
# ------------------------------------------------------------------------------------------
def check_output_dir(out: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """``Path(out)``; UsageError if it is a file, or a non-empty folder without
    ``overwrite``."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise UsageError(f"--out {str(out)!r} is a file; give a folder")
    if p.is_dir() and any(p.iterdir()) and not overwrite:
        raise UsageError(
            f"--out {str(out)!r} already exists and is not empty; pass --overwrite to replace "
            "it (once this run has succeeded) or choose another --out"
        )
    return p


@contextlib.contextmanager
def staged_output(
    out: str | os.PathLike[str], *, overwrite: bool = False, merge: bool = False
) -> Iterator[Path]:
    """Yield a fresh temporary folder next to ``out``; move it into place on success,
    delete it on any failure (``out`` is then left as it was).

    ``merge=False``: the folder becomes ``out`` (an existing non-empty ``out`` needs
    ``overwrite`` and is replaced as a whole). ``merge=True``: every entry of the folder
    replaces its namesake in ``out`` and the other entries of ``out`` stay.
    """
    p = Path(out) if merge else check_output_dir(out, overwrite=overwrite)
    if p.exists() and not p.is_dir():
        raise UsageError(f"--out {str(out)!r} is a file; give a folder")
    with validating(f"--out {str(out)!r}"):
        p.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{p.name}.partial-", dir=p.parent))
    stage.chmod(0o777 & ~current_umask())
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if merge:
        p.mkdir(exist_ok=True)
        for entry in stage.iterdir():
            target = p / entry.name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            os.replace(entry, target)
        stage.rmdir()
        return
    old = None
    if p.exists():
        old = stage.with_name(stage.name.replace(".partial-", ".old-"))
        os.rename(p, old)
    os.rename(stage, p)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------------------------
# progress
# ------------------------------------------------------------------------------------------
@contextlib.contextmanager
def episode_progress(
    desc: str, total: int, enabled: bool = True
) -> Iterator[Callable[[int], None] | None]:
    """A callback ``done -> None`` showing progress over ``total`` episodes on stderr: a tqdm
    bar on a terminal when tqdm is installed, else a line per tenth of the episodes.
    ``None`` when not ``enabled``."""
    if not enabled:
        yield None
        return
    bar: Any = None
    if sys.stderr.isatty():
        with contextlib.suppress(ImportError):
            from tqdm import tqdm

            bar = tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, leave=False)
    every = max(1, total // 10)

    def update(done: int) -> None:
        if bar is not None:
            bar.update(done - bar.n)
        elif done % every == 0 or done == total:
            print(f"  [{desc}] {done}/{total} episodes", file=sys.stderr, flush=True)

    try:
        yield update
    finally:
        if bar is not None:
            bar.close()


def mapping_arg(text: str, what: str) -> dict[str, Any]:
    """A JSON object given on the command line (``--env-kwargs '{"a": 1}'``)."""
    try:
        v = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(
            f"{what}: not valid JSON ({exc.msg} at column {exc.colno}): {text!r}"
        ) from exc
    if not isinstance(v, Mapping):
        raise UsageError(f"{what}: must be a JSON object such as '{{\"key\": 1}}', got {text!r}")
    return dict(v)
