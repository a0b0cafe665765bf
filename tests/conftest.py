"""Shared test setup: float64, strict rank promotion (as diffrax does), and session-scoped fixtures."""

import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")


def _single_threaded_workers() -> None:
    """Each pytest-xdist worker runs XLA on one thread (before JAX starts its CPU backend; the notebook kernels and
    CLI subprocesses inherit it). With one worker per core, XLA's own thread pool per worker oversubscribes the
    cores: two golden-sample diagnoses side by side on this 2-core machine took 381 s and 373 s with XLA's default
    threads, 231 s and 236 s with one thread each (2026-12-21; one alone, default threads: 178–238 s). A single
    process (`-n 0`) keeps XLA's threads; `TORSION_JAX_TEST_THREADS=default` keeps them in the workers too."""
    if not os.environ.get("PYTEST_XDIST_WORKER") or os.environ.get("TORSION_JAX_TEST_THREADS") == "default":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1".strip()


_single_threaded_workers()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


def _shared_compilation_cache() -> str:
    """One JAX persistent compilation cache for the whole test session, shared by the pytest-xdist workers: the
    controller makes a fresh folder (so every session starts cold, as CI does) and the workers, which inherit its
    environment, find it in `TORSION_JAX_TEST_CACHE`. A program that one worker compiled (the diagnosis's likelihood,
    fits and transients have the same shapes for every calibration unit) is loaded, not compiled, by the next
    fixture that needs it, also after `_release_compiled_programs` dropped it from memory. Measured on a golden-sample
    diagnosis (2 s records): 328 s cold, 206 s with its programs in the cache."""
    import tempfile

    path = os.environ.get("TORSION_JAX_TEST_CACHE")
    if not path:
        path = tempfile.mkdtemp(prefix="torsion-jax-test-cache-")
        os.environ["TORSION_JAX_TEST_CACHE"] = path
        os.environ["TORSION_JAX_TEST_CACHE_OWNER"] = str(os.getpid())
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


# TORSION_JAX_TEST_NO_CACHE=1 runs the session without it (to measure what it saves)
_CACHE = None if os.environ.get("TORSION_JAX_TEST_NO_CACHE") else _shared_compilation_cache()

import pytest  # noqa: E402

import torsion_jax as tj  # noqa: E402


@pytest.fixture(scope="session")
def rdu1():
    """The bundled RDU-1 design model."""
    return tj.load_design("rdu1")


@pytest.fixture(scope="session")
def rdu1_design_path():
    return tj.bundled_path("rdu1")


@pytest.fixture(scope="session")
def campaign_dir():
    return tj.bundled_path("rdu1/campaign")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Release every compiled XLA program when a test module ends (`jax.clear_caches`). Each executable holds
    memory mappings of its own (LLVM JIT code), and one interpreter running the whole suite accumulated them past the
    kernel's limit (vm.max_map_count, 65,530 here: +100 mappings per second of testing, measured), which crashed
    XLA in a compilation (segmentation fault). Programs shared across modules are compiled again where needed."""
    yield
    import gc

    problem = sys.modules.get("torsion_jax.problem")  # (not imported here: a module that never fitted must not load it)
    if problem is not None:
        problem.release_programs()  # the fit's and the problem's programs; jax.clear_caches does not see them
    jax.clear_caches()
    gc.collect()


def pytest_unconfigure(config):
    """The session's compilation cache is removed by the process that made it."""
    if _CACHE and os.environ.get("TORSION_JAX_TEST_CACHE_OWNER") == str(os.getpid()):
        import shutil

        shutil.rmtree(_CACHE, ignore_errors=True)
