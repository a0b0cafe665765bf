"""Shared test setup: float64, strict rank promotion (as diffrax does), and session-scoped fixtures."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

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

    jax.clear_caches()
    gc.collect()
