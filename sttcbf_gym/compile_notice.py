"""One line when numba compiles this package's kernels, so that a first use never waits silently.

The vector env (:mod:`sttcbf_gym.envs.omni_robot_vector`), the batched shield
(:mod:`sttcbf_gym.shield_core`, :mod:`sttcbf_gym.plants`) and the corridor search of tube synthesis
(:mod:`sttcbf_gym.tube`) are numba functions with ``cache=True``: the first call after an
install or an upgrade compiles them (about 1-2 minutes on 2 cores), every later process loads
them from the on-disk cache (well under a second). The notice is logged (logger ``sttcbf_gym``,
level WARNING, so Python prints it on stderr when logging is not configured) once per process,
and only when numba really compiles one of them: it listens to numba's ``"numba:compile"``
event, which numba broadcasts after a cache miss and before compiling, so a cache hit prints
nothing. ``logging.getLogger("sttcbf_gym").setLevel(logging.ERROR)`` silences it.
"""

from __future__ import annotations

import logging
import threading

from numba.core import event

__all__ = ["MESSAGE", "announced", "install"]

LOGGER = logging.getLogger("sttcbf_gym")
MESSAGE = (
    "sttcbf_gym: compiling the numba kernels of the shield core, vector env and tube synthesis "
    "(first use after install or upgrade, about 1-2 minutes; cached on disk afterwards)"
)


class _CompileNotice(event.Listener):
    """Logs :data:`MESSAGE` at the first compilation of a function of this package."""

    def __init__(self) -> None:
        self.announced = False
        self._lock = threading.Lock()

    def on_start(self, ev: event.Event) -> None:
        if self.announced:
            return
        dispatcher = (ev.data or {}).get("dispatcher")
        module = getattr(getattr(dispatcher, "py_func", None), "__module__", "") or ""
        if not module.startswith("sttcbf_gym."):
            return
        with self._lock:
            if self.announced:
                return
            self.announced = True
        LOGGER.warning(MESSAGE)

    def on_end(self, ev: event.Event) -> None:
        pass


_LISTENER = _CompileNotice()
_installed = False


def install() -> None:
    """Start listening (idempotent; called by the modules that define numba kernels)."""
    global _installed
    if not _installed:
        event.register("numba:compile", _LISTENER)
        _installed = True


def announced() -> bool:
    """True once the notice was logged in this process (numba compiled a kernel)."""
    return _LISTENER.announced
