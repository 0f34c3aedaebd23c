"""The optional compiled kernels (`_native.c`): whether they are here, and a switch to turn them off.

They are built at install time where a C compiler exists; without them every caller runs its
numpy / torch code (same numbers to float32 rounding, slower). MVDEPTH_NATIVE=0 in the
environment, or `use_native(False)`, turns them off (to compare, or to rule them out).
"""
from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from types import ModuleType
from typing import Any

try:
    from . import _native as _module
except ImportError:  # no compiler at install time
    _module = None

_enabled = os.environ.get("MVDEPTH_NATIVE", "1").strip().lower() not in ("0", "false", "no", "off")


def kernels() -> ModuleType | None:
    """The compiled module, or None where it is missing or turned off."""
    return _module if _enabled else None


def kernel(name: str) -> Callable[..., Any] | None:
    """The compiled function `name`, or None where the module is missing, switched off, or was built
    without it (an older build): the caller then runs its numpy / torch code. Each kernel's caller
    asks once, in the one function that chooses between the two."""
    return getattr(_module, name, None) if _enabled and _module is not None else None


def available() -> bool:
    """Whether the compiled module was built (whatever the switch says)."""
    return _module is not None


def status() -> str:
    """For users: 'on', 'not built' (no compiler at install time), or 'off' (and why)."""
    if _module is None:
        return "not built"
    if _enabled:
        return "on"
    env = os.environ.get("MVDEPTH_NATIVE")
    return f"off (MVDEPTH_NATIVE={env})" if env is not None else "off"


def use_native(enabled: bool) -> bool:
    """Turn the compiled kernels on or off for this process; returns the previous setting."""
    global _enabled
    before, _enabled = _enabled, bool(enabled)
    return before


@contextmanager
def using(enabled: bool) -> Iterator[None]:
    """The block runs with the compiled kernels on or off; the setting before is restored after."""
    before = use_native(enabled)
    try:
        yield
    finally:
        use_native(before)


def workers(threads: int | None) -> int:
    """Threads for the compiled kernels: `threads`, or (None) this machine's cores (at most 8)."""
    if threads is None:
        return max(1, min(os.cpu_count() or 1, 8))
    return int(threads)


def spans(n: int, parts: int) -> list[tuple[int, int]]:
    """[0, n) cut into min(parts, n) (at least 1) contiguous (start, stop) pieces of near-equal size."""
    edges = [round(k * n / max(1, min(parts, n))) for k in range(max(1, min(parts, n)) + 1)]
    return list(zip(edges[:-1], edges[1:]))


_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOL_LOCK = threading.Lock()


def _reset_after_fork() -> None:
    """A forked child (e.g. a DataLoader worker) has none of the parent's pool threads: start afresh."""
    global _POOL_LOCK
    _POOLS.clear()
    _POOL_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def run_parallel(calls: Sequence[Callable[[], Any]]) -> list[Any]:
    """Run the calls at once, the first on this thread and the rest on a shared pool; their results
    in order. The kernels release the GIL, so this is real parallel work. The first error is raised
    after every call has finished."""
    if len(calls) <= 1:
        return [call() for call in calls]
    with _POOL_LOCK:
        pool = _POOLS.get(len(calls) - 1)
        if pool is None:
            pool = _POOLS[len(calls) - 1] = ThreadPoolExecutor(len(calls) - 1, thread_name_prefix="mvdepth")
    jobs = [pool.submit(call) for call in calls[1:]]
    error, results = None, []
    try:
        results.append(calls[0]())
    except BaseException as exc:  # still wait for the others: they write into the caller's buffers
        error = exc
    for job in jobs:
        try:
            results.append(job.result())
        except BaseException as exc:
            error = error or exc
    if error is not None:
        raise error
    return results
