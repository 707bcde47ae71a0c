"""The wind model (flexrig_env.disturbances): Dryden turbulence, 1-cosine gusts, rotor drag."""

import math
import re

import numpy as np
import pytest
from scipy.signal import welch

from flexrig_env.disturbances.wind import (
    ROTOR_DRAG_COEFFICIENT,
    Gust,
    WindField,
    dryden_parameters,
    dryden_psd,
    rotor_drag,
)
from flexrig_env.params import QuadrotorParams

DT = 0.01


def series(field: WindField, steps: int, seed: int) -> np.ndarray:
    field.reset(np.random.default_rng(seed))
    return np.array([field.step() for _ in range(steps)])


@pytest.mark.slow
def test_turbulence_has_the_dryden_variance_and_spectrum():
    """5 m/s of mean wind along x carries the field past the rig: four seeds of 2^17 steps (22
    minutes of air each), their Welch spectra averaged."""
    sigma, lengths = dryden_parameters(1.0, 2.0)
    assert sigma[2] == pytest.approx(1.0 * 0.18523 ** 0.4, rel=1e-3)  # MIL-F-8785C: sigma_w / sigma_u at 10 ft
    spectra, stds = [], []
    for seed in range(4):
        field = WindField(wind=(5.0, 0.0, 0.0), turbulence=1.0, dt=DT, altitude=2.0)
        air = series(field, 2 ** 17, seed) - field.mean  # along x = u, y = v (cross), z = w
        stds.append(air.std(axis=0))
        f, psd = welch(air, fs=1.0 / DT, nperseg=8192, axis=0)
        spectra.append(psd / (2 * np.pi))  # per rad/s, one-sided
    omega, psd = 2 * np.pi * f, np.mean(spectra, axis=0)
    np.testing.assert_allclose(np.mean(stds, axis=0), sigma, rtol=0.06)
    for k in range(3):
        model = dryden_psd(k, omega, sigma[k], lengths[k], 5.0)
        # rad/s bands across the corners (V / L = 0.22 and 1.6 rad/s) and above; the lowest holds 6 bins
        for lo, hi, tol in ((0.05, 0.5, 0.2), (0.5, 5.0, 0.1), (5.0, 50.0, 0.1)):
            band = (omega >= lo) & (omega < hi)
            assert psd[band, k].mean() / model[band].mean() == pytest.approx(1.0, abs=tol), (k, lo)
    # the model's PSD integrates to the variance (its normalisation)
    w = np.linspace(0, 2000, 2_000_001)
    for k in range(3):
        assert np.trapezoid(dryden_psd(k, w, 1.0, 20.0, 5.0), w) == pytest.approx(1.0, abs=0.01)


def test_one_seed_gives_one_gust_of_wind_bit_for_bit():
    make = lambda: WindField(wind=(0.0, 3.0, 0.0), turbulence=0.5, dt=DT,  # noqa: E731
                             gusts=(Gust(start=0.5, duration=1.0, speed=(0.0, 2.0, 0.0)),))
    a, b, c = series(make(), 300, seed=7), series(make(), 300, seed=7), series(make(), 300, seed=8)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    with pytest.raises(RuntimeError, match="before reset"):
        make().step()


def test_a_gust_rises_and_falls_as_one_minus_cosine():
    gust = Gust(start=2.0, duration=4.0, speed=(0.0, 3.0, 0.0))
    assert np.array_equal(gust.at(1.9), np.zeros(3)) and np.array_equal(gust.at(6.1), np.zeros(3))
    np.testing.assert_allclose(gust.at(4.0), [0.0, 3.0, 0.0])  # the peak, mid-gust
    np.testing.assert_allclose(gust.at(3.0), [0.0, 1.5, 0.0])  # a quarter in: half the peak
    still = WindField(gusts=(gust,), dt=0.5)
    still.reset(np.random.default_rng(0))
    speeds = [still.step()[1] for _ in range(14)]  # t = 0.5 ... 7 s: no turbulence, the gust alone
    assert max(speeds) == pytest.approx(3.0) and speeds[0] == 0.0 and speeds[-1] == 0.0


def test_rotor_drag_pushes_a_hovering_drone_downwind_across_its_rotors():
    params = QuadrotorParams()
    hover = math.sqrt(params.hover_thrust / 4 / params.thrust_coefficient)  # rad/s per rotor
    rotors = np.full(4, hover)
    level = np.array([0.0, 0.0, 1.0])
    wind_from_plus_y = np.array([0.0, -3.0, 0.0])  # the air moves toward -y
    force = rotor_drag(rotors, level, np.zeros(3) - wind_from_plus_y)  # the drone at rest
    assert force[1] < 0 and force[0] == 0 and force[2] == 0  # toward -y, nothing along the rotor axis
    assert -force[1] == pytest.approx(4 * hover * ROTOR_DRAG_COEFFICIENT * 3.0)
    assert -force[1] / 3.0 == pytest.approx(0.067, abs=0.001)  # N per m/s at hover (the module's figure)
    np.testing.assert_allclose(rotor_drag(rotors, level, [0.0, 0.0, -2.0]), 0.0)  # climbing: along the axis
    tilted = np.array([math.sin(0.3), 0.0, math.cos(0.3)])  # a rolled disc sees part of a vertical flow
    assert np.linalg.norm(rotor_drag(rotors, tilted, [0.0, 0.0, -2.0])) > 0


@pytest.mark.parametrize("make, message", [
    (lambda: Gust(start=-1.0, duration=1.0, speed=(0, 1, 0)), "start = -1.0"),
    (lambda: Gust(start=0.0, duration=0.0, speed=(0, 1, 0)), "duration = 0.0"),
    (lambda: Gust(start=0.0, duration=1.0, speed=(0, 1)), "speed = (0, 1): expected 3 finite numbers"),
    (lambda: WindField(turbulence=-1.0), "turbulence >= 0"),
    (lambda: WindField(wind=(np.nan, 0, 0)), "expected finite numbers"),
    (lambda: WindField(dt=0.0), "dt = 0.0"),
])
def test_bad_wind_is_refused_naming_the_value(make, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make()
