"""Compiled kernels of the real-time step (issue 6), with the numpy code as the reference.

The step is many small array passes over 10^2 to 10^4 rows; each kernel here does one of
them in one loop (``_kernels_nb``, numba). ``get()`` returns the compiled module, or None
where numba is missing or the kernels are switched off -- every caller then runs its numpy
code, which computes the same values (the tests compare the two).

Switch: the environment variable ``CONTACT_DEFORM_KERNELS=0`` (off for the process), or
``use(False)`` / ``use(True)`` at run time (the benchmark's side-by-side comparison).
"""
from __future__ import annotations

import os
import warnings
from contextlib import contextmanager
from functools import wraps

import numpy as np

# collider shape codes of the compiled SDF (Collider.kernel_shape)
SPHERE, BOX, CAPSULE = 0, 1, 2

_state = {"on": os.environ.get("CONTACT_DEFORM_KERNELS", "1").strip() not in ("0", "false", "off"),
          "mod": None, "error": None}


def get():
    """The compiled kernels module, or None (off, or numba unavailable: ``error()`` says)."""
    if not _state["on"]:
        return None
    mod = _state["mod"]
    if mod is None:
        try:
            from . import _kernels_nb as mod
        except Exception as exc:  # noqa: BLE001 - no numba (or a broken one): numpy path
            _state["error"] = f"{type(exc).__name__}: {exc}"
            mod = False
        _state["mod"] = mod
    return mod or None


def enabled() -> bool:
    return get() is not None


def error() -> str | None:
    """Why the kernels are unavailable (None: they are, or were not asked for yet)."""
    return _state["error"]


def use(on: bool) -> bool:
    """Switch the kernels on or off for this process; returns the previous setting."""
    prev = _state["on"]
    _state["on"] = bool(on)
    return prev


@contextmanager
def using(on: bool):
    """``with kernels.using(False): ...`` runs the block on the numpy path."""
    prev = use(on)
    try:
        yield
    finally:
        use(prev)


def warm() -> bool:
    """Compile (or load from numba's cache) every kernel now, on tiny inputs of the types the
    step passes, so that no step pays for it (a first compile takes seconds; the cache then
    makes it ~0.1 s). Returns whether the kernels are on. The Simulator calls it."""
    k = get()
    if k is None:
        return False
    if _state.get("warm"):
        return True
    try:
        _compile_all(k)
    except Exception as exc:  # noqa: BLE001 - a kernel that does not compile: numpy path
        _state["mod"], _state["error"] = False, f"{type(exc).__name__}: {exc}"
        warnings.warn(f"contact_deform.kernels: compiling failed ({_state['error']}); the step "
                      "runs on numpy", RuntimeWarning, stacklevel=2)
        return False
    _state["warm"] = True
    return True


def _compile_all(k) -> None:
    """Call every kernel once on tiny inputs of the step's types (``warm``)."""
    x, R, t = np.zeros((2, 3)), np.eye(3), np.zeros(3)
    phi, g = np.empty(2), np.empty((2, 3))
    prm = np.full(3, 0.1)
    k.sdf_world(k.SPHERE, prm, x, R, t, phi, g)
    Ei, Ew, rows = np.zeros((2, 2), np.int64), np.zeros((2, 2)), np.arange(2, dtype=np.int64)
    J, vals = np.zeros((2, 3, 3)), np.zeros((2, 3, 2))
    amap = (J, vals, rows, Ei)  # (J0, basis rows, their positions, loc): A = J0 B
    k.affine_hits(k.BOX, prm, R, t, *amap, x, np.zeros(3), rows, np.empty(2, np.int64),
                  np.empty((2, 3)), np.empty(2))
    k.affine_points(*amap, x, np.zeros(3), np.empty((2, 3)))
    k.embed(Ei, Ew, x, np.empty((2, 3)))
    k.max_embed_distance(Ei, Ew, rows, x, x)
    k.embed_rows(Ei, Ew, rows, x, np.empty((2, 3)))
    k.embed_output(Ei, Ew, x, x, np.empty((2, 3)), np.empty(2))
    k.rows_gradient(*amap, rows, x, np.empty(3))
    k.rows_project(*amap, rows, x, np.empty((2, 2)))
    k.sq_dist(x, t, phi)
    k.lbs_nodes(Ei, Ew, x, np.zeros(15), np.array([0, 3, 15], np.int64),
                np.array([0, 1], np.int8), x, np.empty((2, 3)))
    zc, d2, s2 = np.empty((2, 3)), np.empty(2), np.empty(2)
    k.field_frame(x, t, R, 0.1, 0.01, zc, phi, d2, s2)
    nodes, U12 = np.arange(2, dtype=np.int64), np.zeros((3, 12))
    for r in (x, x.astype(np.float32)):  # the runtime's outputs: float32 (default) or float64
        for dr in (np.zeros((2, 3, 3), r.dtype), np.zeros((0, 3, 3), r.dtype)):
            k.field_world(r, dr, zc, phi, d2, s2, 1.0, R, 0.1, nodes, U12)
    k.elastic_energy_gradient(np.zeros(19, np.int64), np.zeros(0, np.int64), np.zeros(0),
                              np.zeros(18), np.zeros(3), np.ones(2), 1.0, 1.0, True, np.empty(3))


def numpy_only(fn):
    """Decorator: run ``fn`` with the kernels off. The offline FEM (the ground truth) keeps
    the numpy SDFs, so generated data stay bit-identical to runs without the kernels: its
    Newton stop is sensitive to the last bits of phi (measured: the benchmark's jelly + sphere
    solve converges in 50 iterations on numpy and runs to its limit of 60 with the kernels'
    rounding)."""
    @wraps(fn)
    def run(*a, **kw):
        with using(False):
            return fn(*a, **kw)
    return run


def f64(a: np.ndarray) -> np.ndarray:
    """a as a C-contiguous float64 array (no copy when it is one)."""
    return np.ascontiguousarray(a, np.float64)


def i64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, np.int64)
