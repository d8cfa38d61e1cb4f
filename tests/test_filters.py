"""The solve's numpy filters against scipy, which they replace at run time
(scipy is a test-time dependency only).

moving_mean and pchip must give scipy's numbers bit for bit (the fixtures'
outputs stay byte-identical); the zero-phase low-pass, a recursive filter
computed by blocks, to within rounding (its last bits depend on the order of
the sums). The failure modes: the short takes (16 to 50 frames, shorter than
the filter's reach or its odd extension), block edges, many channels at once,
other rates and cutoffs, flat stretches and turns of a PCHIP, windows longer
than the take. Inputs are finite (the clean stage fills every gap first)."""
import subprocess
import sys

import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator
from scipy.ndimage import uniform_filter1d
from scipy.signal import butter, sosfilt, sosfilt_zi, sosfiltfilt

from mocap7.solve import clean
from mocap7.solve import filters as FI

RATES_CUTOFFS = [(100.0, 6.0), (30.0, 6.0), (120.0, 2.0), (60.0, 12.0), (100.0, 0.5), (30.0, 14.0)]


def _walk(r, shape, step=0.01):
    return np.cumsum(r.normal(0, step, shape), axis=0) + r.normal(0, 1, shape[1:])


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 9, 16, 31, 50, 51, 200])
def test_moving_mean_is_scipys_uniform_filter_bit_for_bit(n):
    r = np.random.default_rng(n)
    for shape, axis in (((500,), 0), ((300, 7, 3), 0), ((6, 2, 700), -1), ((40, 9), 1), ((17, 4), 0)):
        x = r.normal(0, 3, shape) * r.choice([1e-3, 1.0, 1e3], shape)
        got = FI.moving_mean(x, n, axis=axis)
        np.testing.assert_array_equal(got, uniform_filter1d(x, n, axis=axis, mode="nearest"))
        assert got.shape == x.shape and got.flags.c_contiguous


def test_moving_mean_of_a_window_longer_than_the_take_and_of_zeros():
    r = np.random.default_rng(1)
    for F in (1, 2, 3, 10):
        x = r.normal(size=(F, 5))
        for n in (3, 7, 25):
            np.testing.assert_array_equal(FI.moving_mean(x, n), uniform_filter1d(x, n, axis=0, mode="nearest"))
    z = -np.zeros((20, 3))                                # -0.0 everywhere: scipy's sum starts at +0.0
    want = uniform_filter1d(z, 5, axis=0, mode="nearest")
    got = FI.moving_mean(z, 5)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))
    x = r.normal(size=(30, 2))
    assert FI.moving_mean(x, 5) is not x and np.shares_memory(FI.moving_mean(x, 5), x) is False


def _pchip_cases(r):
    for K in (2, 3, 4, 5, 12, 300):
        x = np.sort(r.choice(5 * K, K, replace=False)).astype(float)
        if K > 4:
            x[K // 2:] += r.random()                       # uneven spacing, not only integers
        y = np.cumsum(r.normal(0, 1, (K, 3)), axis=0)
        if K > 10:
            y[3:7] = y[3]                                  # flat stretch: zero slopes
            y[K // 2] += 5.0                               # a peak: the slopes change sign
        yield x, y


def test_pchip_is_scipys_pchip_interpolator_bit_for_bit():
    r = np.random.default_rng(2)
    for x, y in _pchip_cases(r):
        xi = np.concatenate([r.uniform(x[0], x[-1], 200), x, [x[-1]]])     # between, at the knots, at the end
        want = PchipInterpolator(x, y, axis=0, extrapolate=False)(xi)
        np.testing.assert_array_equal(FI.pchip(x, y, xi), want)
        np.testing.assert_array_equal(FI.pchip(x, y[:, 1], xi), want[:, 1])   # one channel


def test_pchip_end_slopes_where_the_one_sided_estimate_overshoots_or_turns():
    # the three-point end estimate against the end piece's sign (set to zero)
    # and past three times its slope where the slopes change sign (clipped)
    for y in ([0.0, 1.0, 1.1, 5.0], [0.0, 1.0, -3.0, 2.0], [0.0, 0.1, 3.0, 0.0], [2.0, 2.0, 1.0, 1.0]):
        x = np.array([0.0, 1.0, 3.0, 3.5])
        y = np.array(y)[:, None]
        xi = np.linspace(0, 3.5, 36)
        np.testing.assert_array_equal(FI.pchip(x, y, xi), PchipInterpolator(x, y, axis=0)(xi))


@pytest.mark.parametrize("rate,cut", RATES_CUTOFFS)
def test_butterworth_coefficients_and_steady_state_are_scipys(rate, cut):
    sos = butter(2, cut / (0.5 * rate), output="sos")
    b, a = FI.butter2(cut, rate)
    np.testing.assert_allclose(np.concatenate([b, a]), sos[0], rtol=1e-14, atol=1e-17)
    # scipy solves a linear system for the steady state; at low cutoffs its own error is ~1e-12
    np.testing.assert_allclose(FI.steady_state(b, a), sosfilt_zi(sos)[0], rtol=0, atol=2e-12)


@pytest.mark.parametrize("rate,cut", RATES_CUTOFFS)
def test_biquad_by_blocks_is_sosfilt_to_within_rounding(rate, cut):
    r = np.random.default_rng(3)
    sos = butter(2, cut / (0.5 * rate), output="sos")
    b, a = sos[0, :3], sos[0, 3:]
    L = FI.BLOCK
    for N in (1, 2, L - 1, L, L + 1, 3 * L + 5, 5000):
        x = _walk(r, (N, 4)).T.copy()
        z = r.normal(size=(4, 2))
        want, _ = sosfilt(sos, x, axis=-1, zi=z[None])
        got = FI.biquad(x, b, a, z)
        # relative to the signal's size (low cutoffs: scipy's own rounding is ~1e-13)
        scale = np.abs(want).max() + np.abs(z).max()
        assert np.abs(got - want).max() <= (2e-13 if cut / rate < 0.02 else 2e-14) * scale, N


@pytest.mark.parametrize("rate,cut", RATES_CUTOFFS)
@pytest.mark.parametrize("F", [16, 17, 20, 33, 46, 47, 50, 64, 129, 1000])
def test_lowpass_is_scipys_sosfiltfilt_with_odd_padding_to_within_rounding(rate, cut, F):
    r = np.random.default_rng(F)
    x = _walk(r, (F, 7, 3), step=0.05)
    sos = butter(2, cut / (0.5 * rate), output="sos")
    want = sosfiltfilt(sos, x, axis=0, padtype="odd", padlen=min(F - 1, 45))
    got = clean.lowpass(x, rate, cut)
    assert got.shape == x.shape
    tol = (2e-12 if cut / rate < 0.02 else 2e-14) * np.abs(x).max()
    assert np.abs(got - want).max() <= tol
    # along another axis, and the (F, 7, 4) quaternion channels with the positions
    np.testing.assert_array_equal(clean.lowpass(np.moveaxis(x, 0, 2), rate, cut, axis=2), np.moveaxis(got, 0, 2))


def test_lowpass_leaves_what_it_cannot_filter_alone():
    x = np.ones((15, 3))
    assert clean.lowpass(x, 100.0, 6.0) is x              # shorter than 16 frames
    y = np.ones((100, 3))
    for cut in (None, 0.0, 50.0, 70.0):                   # off, or at / above half the rate
        assert clean.lowpass(y, 100.0, cut) is y


def test_the_solve_imports_no_scipy():
    """scipy costs ~1 s a process; the solve of a take (and --help) must not load it."""
    code = ("import sys\n"
            "from mocap7.jobs.solve_take import solve_take\n"
            "import mocap7.cli.main\n"
            "solve_take(sys.argv[1], sys.argv[2])\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('scipy', 'matplotlib'))\n"
            "print(' '.join(bad) or 'none')\n")
    import pathlib
    import tempfile
    root = pathlib.Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as d:
        out = subprocess.run([sys.executable, "-c", code, str(root / "fixtures" / "walk_normal.m7"),
                              str(pathlib.Path(d) / "x.bvh")], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "none"


def test_help_loads_no_numpy():
    """`mocap7 --help` stays under 0.15 s: the command group and its options
    load no numpy (each command imports the library when it runs)."""
    code = ("import contextlib, io, sys\n"
            "from mocap7.cli.main import cli\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            "        cli.main(['--help'], prog_name='mocap7')\n"
            "    except SystemExit:\n"
            "        pass\n"
            "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in ('numpy', 'scipy'))) or 'none')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "none"
