"""Shared test setup: headless rendering, quiet GitPython, the CPU thread count CI has, and the order
pytest-xdist hands the files out in (the README's test command runs one worker per core)."""

import os
import tempfile

import pytest
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# pipeline: auto's measured choices go to a cache of this test session, not the user's home
os.environ.setdefault("OFFENC_BENCH_CACHE", tempfile.mkdtemp(prefix="offenc-bench-cache-"))

# Under pytest-xdist each worker gets its share of the cores: a worker with as many torch threads as the
# machine has cores makes OpenMP spin against the other workers (several times slower, mostly system time).
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    _CORES = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    torch.set_num_threads(max(1, _CORES // _WORKERS))


@pytest.hookimpl(optionalhook=True)  # a hook of pytest-xdist: unknown when it is not loaded
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker per core, and one more on a small machine. Several tests mostly wait (on
    a Ray cluster starting and stopping, on child processes they kill and restart: on 2 cores the Ray
    file took 630 s of wall time for 214 s of CPU), and the extra worker keeps both cores busy meanwhile."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return cores + 1 if cores <= 4 else cores


def pytest_configure(config: pytest.Config) -> None:
    # pytest-xdist hands out the files with the most tests first; the order below matters more (the
    # one-test quick-suite file takes 10 minutes and would otherwise start last, as the run's tail).
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


_YIELDED = False


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under pytest-xdist, every worker but the one running the ``long_pole`` test (the README's first
    command, the test the whole run waits for) lowers its own priority (``nice`` +5, inherited by the
    processes its tests start) before its first other test: the long pole then keeps a core while the
    other workers share the rest, and the run ends when the long pole does instead of after it."""
    global _YIELDED
    if _YIELDED or _WORKERS <= 1 or item.get_closest_marker("long_pole") is not None:
        return
    _YIELDED = True
    if hasattr(os, "nice"):
        os.nice(5)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files holding ``slow`` tests first, longest first (``@pytest.mark.slow(minutes=N)``: the
    measured minutes of the file's longest test on one CI core, 1 when not given), the rest in their
    usual order: with ``--dist loadfile`` a file runs on one worker, so the longest files must start
    first or the whole run waits on them at its end."""
    minutes: dict = {}
    for item in items:
        for marker in item.iter_markers("slow"):
            minutes[item.path] = max(minutes.get(item.path, 0), marker.kwargs.get("minutes", 1))
    items.sort(key=lambda item: -minutes.get(item.path, 0))


@pytest.fixture(scope="module")
def one_torch_thread():
    """Run a module's tests on one torch thread: tiny, dispatch-bound models are as fast on one thread
    when the machine is idle and many times faster when its two cores are shared (OpenMP spin-waits)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
