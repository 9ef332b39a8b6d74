"""A compiled RK4 step of the coupled plant, for the mechanisms whose model is closed-form.

Why: the emulator integrates one period of the gymnast per SYNC; in numpy that costs about
250 µs per 1 ms period (some 60 numpy calls per derivative, four derivatives per step, each call
~1 µs of overhead on 4×4 arrays), most of a lockstep cycle's budget. The same arithmetic compiled
by numba costs a few µs. It computes exactly what :meth:`CoupledPlant.derivatives` computes (the
tests compare both to 1e-12), for the gymnast (paper 001) and the bare shaft; other mechanisms
(the excavator, a user's) take the numpy path. numba is optional: without it everything runs,
slower.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from plant_emulator.mechanisms.base import FloatArray, Mechanism
from plant_emulator.mechanisms.gymnast import Gymnast
from plant_emulator.mechanisms.shaft import Shaft

__all__ = ["KernelModel", "compiled_stepper", "mechanism_kernel"]

try:  # numba is a dependency; should it be missing, the numpy path serves
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

# Module-level kernels, so that numba's on-disk cache (``__pycache__``) is hit by every later
# process: kernels built inside a function are closures to numba, and ``rk4`` calling a closure's
# ``derivatives`` was compiled again by every process (1.4 s at start-up) and added one more
# cache entry each time.
_jit: Callable[[Any], Any] = njit(cache=True) if HAVE_NUMBA else (lambda f: f)

Stepper = Callable[[FloatArray, FloatArray, float, int, Any], FloatArray]


# fmt: off
@_jit
def derivatives(x, u, powered, kind, D, I_link, gk, inertia0, load0, act, servo_idx,
                gear, KT, KE, Kpi, Ki, Rs, L, Rloop, imax, vmax, backemf, k0,
                extra, damp, ideal_idx, limits):
    n = D.shape[0]
    q = x[:n]
    qd = x[n : 2 * n]
    M = np.zeros((n, n))
    bias = np.zeros(n)
    if kind == 0:  # gymnast, relative coordinates, see Gymnast
        phi = np.cumsum(q)
        phid = np.cumsum(qd)
        Mphi = np.empty((n, n))
        c = np.zeros(n)
        for a in range(n):
            for b in range(n):
                d = phi[a] - phi[b]
                Mphi[a, b] = D[a, b] * np.cos(d)
                c[a] += D[a, b] * np.sin(d) * phid[b] * phid[b]
            Mphi[a, a] += I_link[a]
        h = c + gk * np.sin(phi)
        # M = T' Mphi T and bias = T' h, T lower triangular ones: suffix sums
        for a in range(n - 1, -1, -1):
            for b in range(n - 1, -1, -1):
                v = Mphi[a, b]
                if a + 1 < n:
                    v += M[a + 1, b]
                if b + 1 < n:
                    v += M[a, b + 1]
                if a + 1 < n and b + 1 < n:
                    v -= M[a + 1, b + 1]
                M[a, b] = v
            bias[a] = h[a] + (bias[a + 1] if a + 1 < n else 0.0)
    else:  # shaft
        M[0, 0] = inertia0
        bias[0] = load0
    xd = np.empty_like(x)
    xd[:n] = qd
    tau = np.zeros(n)
    ns = servo_idx.shape[0]
    for s in range(ns):
        k = servo_idx[s]
        j = act[k]
        i = x[2 * n + s]
        omega = gear[s] * qd[j]
        it = u[k] / (gear[s] * KT[s])
        it = min(max(it, -imax[s]), imax[s])
        if backemf[s]:
            Icmd = (Rloop[s] * it + KE[s] * omega) / Kpi[s]
        else:
            Icmd = it / k0[s]
        v = min(max(Kpi[s] * (Icmd - Ki[s] * i), -vmax[s]), vmax[s])
        di = (v - Rs[s] * i - KE[s] * omega) / L[s]
        xd[2 * n + s] = di if powered[k] else 0.0
        tau[j] += gear[s] * KT[s] * i
    for m in range(ideal_idx.shape[0]):
        k = ideal_idx[m]
        tau[act[k]] += min(max(u[k], -limits[k]), limits[k])
    for a in range(n):
        M[a, a] += extra[a]
    xd[n : 2 * n] = np.linalg.solve(M, tau - bias - damp * qd)
    return xd

@_jit
def rk4(x, u, h, steps, powered, kind, D, I_link, gk, inertia0, load0, act, servo_idx,
        gear, KT, KE, Kpi, Ki, Rs, L, Rloop, imax, vmax, backemf, k0, extra, damp,
        ideal_idx, limits):
    for _ in range(steps):
        k1 = derivatives(x, u, powered, kind, D, I_link, gk, inertia0, load0, act, servo_idx,
                         gear, KT, KE, Kpi, Ki, Rs, L, Rloop, imax, vmax, backemf, k0,
                         extra, damp, ideal_idx, limits)
        k2 = derivatives(x + 0.5 * h * k1, u, powered, kind, D, I_link, gk, inertia0, load0,
                         act, servo_idx, gear, KT, KE, Kpi, Ki, Rs, L, Rloop, imax, vmax,
                         backemf, k0, extra, damp, ideal_idx, limits)
        k3 = derivatives(x + 0.5 * h * k2, u, powered, kind, D, I_link, gk, inertia0, load0,
                         act, servo_idx, gear, KT, KE, Kpi, Ki, Rs, L, Rloop, imax, vmax,
                         backemf, k0, extra, damp, ideal_idx, limits)
        k4 = derivatives(x + h * k3, u, powered, kind, D, I_link, gk, inertia0, load0, act,
                         servo_idx, gear, KT, KE, Kpi, Ki, Rs, L, Rloop, imax, vmax,
                         backemf, k0, extra, damp, ideal_idx, limits)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x
# fmt: on


class KernelModel(NamedTuple):
    """What the compiled step needs of a coupled plant, as plain numbers and arrays.

    Built by :meth:`plant_emulator.plant.CoupledPlant.warm_up` from its own data (this module
    never reads a plant); the names are those of :func:`derivatives`, the equations those of
    :mod:`plant_emulator.plant`. Mechanism: ``kind`` 0 (gymnast: ``D`` kg·m², ``I_link`` kg·m²,
    ``gk`` N·m) or 1 (shaft: ``inertia0`` kg·m², ``load0`` N·m). Drives: ``act`` the actuated
    coordinate of each drive, ``servo_idx`` / ``ideal_idx`` which drives are servo / ideal, then
    per servo drive the gear ratio, ``K_T``, ``K_E``, ``K_pi``, ``K_i``, ``R_s``, ``L``, the loop
    resistance, the current and voltage limits, the back-EMF mapping flag and the standstill
    gain; per coordinate the reflected rotor inertia ``extra`` (kg·m²) and damping ``damp``
    (N·m·s/rad); per drive the torque ``limits`` (N·m) of the ideal drives.
    """

    kind: int
    D: FloatArray
    I_link: FloatArray
    gk: FloatArray
    inertia0: float
    load0: float
    act: Any
    servo_idx: Any
    gear: FloatArray
    KT: FloatArray
    KE: FloatArray
    Kpi: FloatArray
    Ki: FloatArray
    Rs: FloatArray
    L: FloatArray
    Rloop: FloatArray
    imax: FloatArray
    vmax: FloatArray
    backemf: Any
    k0: FloatArray
    extra: FloatArray
    damp: FloatArray
    ideal_idx: Any
    limits: FloatArray


def mechanism_kernel(
    mech: Mechanism,
) -> tuple[int, FloatArray, FloatArray, FloatArray, float, float] | None:
    """``(kind, D, I_link, gk, inertia0, load0)`` of a mechanism with a compiled kernel, or None
    (numba missing, or a mechanism without a closed-form kernel: the numpy path serves)."""
    if not HAVE_NUMBA:
        return None
    if type(mech) is Gymnast:
        return (
            0,
            np.ascontiguousarray(mech.coupling, dtype=float),
            np.asarray(mech.I, dtype=float),
            np.asarray(mech.gravity_moments, dtype=float),
            0.0,
            0.0,
        )
    if type(mech) is Shaft:
        z = np.zeros(1)
        return 1, np.zeros((1, 1)), z, z, float(mech.inertia), float(mech.load_torque)
    return None


def compiled_stepper(model: KernelModel, n_state: int, n_drives: int) -> Stepper:
    """A compiled ``(x, u, h, steps, powered) -> x``: RK4 over ``steps`` sub-steps of ``h`` s
    with the torque commands ``u`` (N·m) held, the state laid out as in
    :mod:`plant_emulator.plant` (``n_state`` entries, ``n_drives`` commands)."""
    args = tuple(model)
    all_on = np.ones(n_drives, dtype=np.bool_)

    def step(
        x: FloatArray, u: FloatArray, h: float, steps: int, powered: Sequence[bool] | None
    ) -> FloatArray:
        p = all_on if powered is None else np.asarray(powered, dtype=np.bool_)
        x = np.asarray(x, dtype=float)
        out: FloatArray = rk4(x, np.asarray(u, dtype=float), h, steps, p, *args)
        return out

    # load (or compile) the kernel now, at construction, not in the first cycle of a run
    step(np.zeros(n_state), np.zeros(n_drives), 1e-4, 1, None)
    return step
