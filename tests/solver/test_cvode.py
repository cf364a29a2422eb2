"""CVODE integration of the augmented Bloch-sensitivity system (solver/cvode.py).

References are closed forms: free relaxation and precession (Mz(t) = M0 + (Mz0 − M0)·e^{−R1 t},
Mxy(t) = Mxy0·e^{−(R2 + iΔω) t} in this frame's convention) with its analytic R1/R2 derivatives,
a rotation for a constant RF field without relaxation, and central finite differences of the
integrated magnetisation for the sensitivities during a shaped pulse.
"""
import numpy as np
import pytest
from helpers import exact
from helpers.messages import assert_readable

from blochmap.solver import bloch, cvode
from blochmap.solver.cvode import BlockField, BlockIntegrator, IntegrationError
from blochmap.solver.pulses import PulseShape

HZ = 2 * np.pi  #: rad/s per Hz
TIGHT = dict(rtol=1e-11, atol=1e-13)
TAU = 0.05  #: free-relaxation interval [s]

#: (T1 [s], T2 [s], Δω [rad/s]) of the free-relaxation voxels
VOXELS = np.array([(0.3, 0.02, 0.0), (1.0, 0.1, 35 * HZ), (2.5, 0.5, -80 * HZ),
                   (0.8, 0.06, 150 * HZ)])


def field_of(voxels, b1=1.0, **kwargs) -> BlockField:
    t1, t2, wz = np.asarray(voxels, float).T
    n = t1.size
    return BlockField(r1=1.0 / t1, r2=1.0 / t2, b1=np.broadcast_to(b1, (n,)).astype(float),
                      wz=wz, shape=(bloch.N_GROUPS, 3, n), **kwargs)


def tilted_start(n, flip=np.radians(70.0), phase=np.radians(20.0)) -> np.ndarray:
    """Augmented state with M rotated from +z by ``flip`` about (cos φ, sin φ, 0), S = 0."""
    y0 = np.zeros((bloch.N_GROUPS, 3, n))
    y0[bloch.GROUP_M] = np.array([-np.sin(phase) * np.sin(flip), np.cos(phase) * np.sin(flip),
                                  np.cos(flip)])[:, None]
    return y0


def relaxation_solution(m0, voxels, tau):
    """M(τ), ∂M/∂R1, ∂M/∂R2 of free relaxation from M(0) = m0 (3, V) with S(0) = 0."""
    t1, t2, wz = np.asarray(voxels, float).T
    e1, e2 = np.exp(-tau / t1), np.exp(-tau / t2)
    transverse = (m0[0] + 1j * m0[1]) * e2 * np.exp(-1j * wz * tau)
    mz = 1.0 + (m0[2] - 1.0) * e1
    m = np.array([transverse.real, transverse.imag, mz])
    d_r1 = np.array([0 * mz, 0 * mz, -tau * (m0[2] - 1.0) * e1])
    d_r2 = np.array([-tau * m[0], -tau * m[1], 0 * mz])
    return m, d_r1, d_r2


def test_free_relaxation_matches_analytic_solution():
    """Default tolerances: M and its R1/R2 sensitivities close to the closed form.

    CVODE controls the local error (rtol 1e-8); the global error of the oscillating transverse
    part grows with the precession angle |Δω|·τ (measured: 1.2e-6 after 47 rad at 150 Hz), so
    each voxel is allowed 1e-7·(1 + |Δω|·τ).
    """
    y0 = tilted_start(len(VOXELS))
    y = BlockIntegrator().integrate(field_of(VOXELS), y0, TAU)
    m, d_r1, d_r2 = relaxation_solution(y0[bloch.GROUP_M], VOXELS, TAU)
    allowed = 1e-7 * (1.0 + np.abs(VOXELS[:, 2]) * TAU)
    for group, reference in ((bloch.GROUP_M, m), (bloch.GROUP_R1, d_r1),
                             (bloch.GROUP_R2, d_r2)):
        error = np.max(np.abs(y[group] - reference), axis=0)
        assert np.all(error < allowed), (group, error)
    assert np.max(np.abs(y[bloch.GROUP_B1])) < 1e-12  # no RF: B1 has no effect


def test_tolerances_are_honoured():
    """Tighter rtol/atol give a (much) smaller error; each error is of the order asked for."""
    y0 = tilted_start(len(VOXELS))
    m = relaxation_solution(y0[bloch.GROUP_M], VOXELS, TAU)[0]
    errors = {}
    for rtol in (1e-4, 1e-7, 1e-10):
        y = BlockIntegrator(rtol=rtol, atol=rtol * 1e-2).integrate(field_of(VOXELS), y0, TAU)
        errors[rtol] = np.max(np.abs(y[bloch.GROUP_M] - m))
    # the global error is a multiple of the local tolerance that grows with the precession
    # angle (measured 60·rtol at 1e-4, 90·rtol at 1e-7, 60·rtol at 1e-10 for 47 rad)
    for rtol, error in errors.items():
        assert error < 200 * rtol, (rtol, error)
    assert errors[1e-10] < errors[1e-7] < errors[1e-4]


def test_recovery_from_zero_is_driven_by_the_source_weight():
    """From M = 0: weight 1 gives Mz = 1 − e^{−R1 τ}; weight 0 (propagator column) stays 0."""
    n = len(VOXELS)
    data = field_of(np.vstack([VOXELS, VOXELS]), weight=np.repeat([1.0, 0.0], n))
    y = BlockIntegrator(**TIGHT).integrate(data, np.zeros(data.shape), TAU)
    r1 = 1.0 / VOXELS[:, 0]
    assert np.allclose(y[bloch.GROUP_M, 2, :n], 1.0 - np.exp(-r1 * TAU), rtol=0, atol=1e-10)
    assert np.allclose(y[bloch.GROUP_R1, 2, :n], TAU * np.exp(-r1 * TAU), rtol=0, atol=1e-10)
    assert np.max(np.abs(y[:, :, n:])) == 0.0


def test_voxels_in_one_system_are_independent():
    """One CVODE system of V voxels gives each voxel what its own solve gives (to tolerance)."""
    y0 = tilted_start(len(VOXELS))
    y0[1:] = np.random.default_rng(3).standard_normal(y0[1:].shape)  # non-zero sensitivities
    integrator = BlockIntegrator(**TIGHT)
    together = integrator.integrate(field_of(VOXELS), y0, TAU)
    for v in range(len(VOXELS)):
        alone = integrator.integrate(field_of(VOXELS[v:v + 1]), y0[:, :, v:v + 1], TAU)
        assert np.max(np.abs(together[:, :, v:v + 1] - alone)) < 1e-9


@pytest.mark.parametrize("phase", [0.0, np.radians(30.0), np.pi],
                         ids=["0deg", "30deg", "180deg"])
def test_constant_rf_without_relaxation_is_a_rotation(phase):
    """ω1 constant, on resonance, no relaxation: M from +z is rotated by θ = B1·ω1·τ about
    (cos φ, sin φ, 0), and ∂M/∂B1 = ω1·τ·∂M/∂θ."""
    tau, omega1 = 1e-3, np.radians(90.0) / 1e-3
    b1 = np.array([0.6, 1.0, 1.4])
    n = b1.size
    data = BlockField(r1=np.zeros(n), r2=np.zeros(n), b1=b1, wz=np.zeros(n),
                      weight=0.0, omega1=lambda t: omega1, phase=phase, shape=(4, 3, n))
    y0 = np.zeros(data.shape)
    y0[bloch.GROUP_M, 2] = 1.0
    y = BlockIntegrator(**TIGHT).integrate(data, y0, tau)
    theta = b1 * omega1 * tau
    m = np.array([-np.sin(phase) * np.sin(theta), np.cos(phase) * np.sin(theta), np.cos(theta)])
    dm = omega1 * tau * np.array([-np.sin(phase) * np.cos(theta),
                                  np.cos(phase) * np.cos(theta), -np.sin(theta)])
    assert np.max(np.abs(y[bloch.GROUP_M] - m)) < 1e-9
    assert np.max(np.abs(y[bloch.GROUP_B1] - dm)) < 1e-8
    flips = [exact.flip_angle_reached(y[bloch.GROUP_M, :, v]) for v in range(n)]
    assert np.allclose(flips, theta, rtol=0, atol=1e-9)


def test_sensitivities_during_a_shaped_pulse_match_finite_differences():
    """S_R1, S_R2, S_B1 after a 2 ms sinc pulse with relaxation and off-resonance.

    All perturbed voxels (p·(1 ± h) for each parameter) are columns of one system.  Central
    differences with h = 1e-4 have truncation error ~h² ≈ 1e-8 and integration noise
    ~rtol/h ≈ 1e-7, both far below the 1e-5 relative tolerance.
    """
    pulse = PulseShape("sinc", 2e-3, 4.0)
    flip, phase, h = np.radians(120.0), np.radians(45.0), 1e-4
    base = {"r1": np.array([3.0, 1.0]), "r2": np.array([60.0, 15.0]),
            "b1": np.array([1.0, 0.8])}
    wz_base = np.array([100 * HZ, -40 * HZ])
    columns = {name: [value] for name, value in base.items()}
    for perturbed in base:
        for sign in (1.0, -1.0):
            for name, value in base.items():
                columns[name].append(value * (1 + sign * h) if name == perturbed else value)
    values = {name: np.concatenate(parts) for name, parts in columns.items()}
    n = values["r1"].size
    data = BlockField(values["r1"], values["r2"], values["b1"], np.tile(wz_base, n // 2),
                      omega1=lambda t: pulse.amplitude_at(t, flip), phase=phase,
                      shape=(4, 3, n))
    y0 = np.zeros(data.shape)
    y0[bloch.GROUP_M, 2] = 1.0
    y = BlockIntegrator(**TIGHT).integrate(data, y0, pulse.duration)
    v = wz_base.size
    groups = {"r1": bloch.GROUP_R1, "r2": bloch.GROUP_R2, "b1": bloch.GROUP_B1}
    for number, (name, group) in enumerate(groups.items()):
        plus = y[bloch.GROUP_M, :, v * (1 + 2 * number): v * (2 + 2 * number)]
        minus = y[bloch.GROUP_M, :, v * (2 + 2 * number): v * (3 + 2 * number)]
        finite = (plus - minus) / (2 * h * base[name])
        analytic = y[group, :, :v]
        error = np.max(np.abs(finite - analytic)) / np.max(np.abs(analytic))
        assert error < 1e-5, f"{name}: {error:.1e}"


def test_integration_stops_at_the_block_end():
    """The RF envelope is never evaluated beyond the block (tstop): a discontinuity there
    would otherwise leak into the last step."""
    times = []

    def omega1(t):
        times.append(t)
        return 2000.0

    data = field_of(VOXELS[:2], omega1=omega1)
    BlockIntegrator().integrate(data, tilted_start(2), 1e-3)
    assert times and min(times) >= 0.0 and max(times) <= 1e-3


def test_zero_duration_returns_a_copy_and_inputs_are_kept():
    y0 = tilted_start(len(VOXELS))
    original = y0.copy()
    data = field_of(VOXELS)
    same = BlockIntegrator().integrate(data, y0, 0.0)
    assert np.array_equal(same, y0) and same is not y0 and same.shape == data.shape
    same[:] = 7.0
    after = BlockIntegrator().integrate(data, y0, TAU)
    assert np.array_equal(y0, original) and after.shape == data.shape


def test_flat_initial_state_is_accepted():
    """y0 may come flat (12·V,) as CVODE stores it; the result has data.shape."""
    y0 = tilted_start(len(VOXELS))
    integrator = BlockIntegrator()
    shaped = integrator.integrate(field_of(VOXELS), y0, TAU)
    flat = integrator.integrate(field_of(VOXELS), y0.reshape(-1), TAU)
    assert np.array_equal(shaped, flat)


def test_step_counter_accumulates():
    integrator = BlockIntegrator()
    integrator.integrate(field_of(VOXELS), tilted_start(len(VOXELS)), TAU)
    first = integrator.rhs_evaluations
    integrator.integrate(field_of(VOXELS), tilted_start(len(VOXELS)), TAU)
    assert first > 0 and integrator.rhs_evaluations == 2 * first


def test_failure_raises_integration_error(monkeypatch):
    """A block CVODE cannot finish within MAX_STEPS is one readable IntegrationError."""
    monkeypatch.setattr(cvode, "MAX_STEPS", 3)
    with pytest.raises(IntegrationError) as error:
        BlockIntegrator().integrate(field_of(VOXELS), tilted_start(len(VOXELS)), 5.0)
    assert_readable(error, "CVODE", "5 s")
    assert isinstance(error.value, RuntimeError)


def test_block_field_rf_components():
    """rf(t) = ω1(t)·(cos φ, sin φ); no envelope means free precession (0, 0)."""
    data = field_of(VOXELS[:1], omega1=lambda t: 10.0 * t, phase=np.radians(60.0))
    assert np.allclose(data.rf(2.0), (20.0 * 0.5, 20.0 * np.sqrt(3) / 2))
    assert field_of(VOXELS[:1]).rf(0.3) == (0.0, 0.0)
