"""Fuzz test of the streaming front end (hypothesis, derandomised, so deterministic).

Random sample streams go through :class:`FieldFrontend` (push_imu / push_mag /
set_handshake / flush in a random order) and :class:`LockIn.push`: stamps with repeats,
steps backwards, gaps and huge jumps; values with NaN, +-inf, huge and subnormal numbers;
empty chunks. The only exceptions allowed are :class:`EmfusionError` subclasses, and every
output marked valid must be finite (with a finite, non-negative variance).
Found and fixed with it: ``usable_imu`` crashed (NumPy reshape error) when the front end
got its handshake with no gyro samples buffered; the windowed demodulator crashed on
samples pushed after ``flush()``; mismatched chunk shapes and NaN float stamps gave NumPy
errors (now DiveError naming the topic).
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from emfusion.config import load_config
from emfusion.errors import EmfusionError
from emfusion.frontend.handshake import manual_handshake
from emfusion.frontend.lockin import LockIn
from emfusion.frontend.pipeline import FieldFrontend

CFG = load_config()
T0 = 1_700_000_000_000_000_000
DT = 5_000_000  # 200 Hz
# EMFUSION_FUZZ_EXAMPLES=500 for a longer (still derandomised) hunt
SETTINGS = settings(max_examples=int(os.environ.get("EMFUSION_FUZZ_EXAMPLES", "40")), deadline=None,
                    derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# stamp increments [ns]: nominal, jittered, repeated, backwards, gaps, a huge jump
STEP = st.sampled_from([DT, DT, DT, DT, DT + 1_000_000, DT - 2_000_000, 0, -DT, -3 * DT,
                        40 * DT, 700 * DT, 10**12, -(10**12)])
VALUE = st.one_of(
    st.floats(-3e-5, 3e-5),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-310, 0.0, 2.5e-4, -2.5e-4]),
)


@st.composite
def chunk(draw, max_len: int = 120):
    """(steps, values, signal): stamp increments, (n, 3) samples and whether the samples
    carry the beacon tones (so that some windows actually come out valid)."""
    n = draw(st.integers(0, max_len))
    steps = draw(st.lists(STEP, min_size=n, max_size=n))
    k = draw(st.integers(0, 3))  # a few bad values per chunk
    bad = draw(st.lists(st.tuples(st.integers(0, max(n - 1, 0)), st.integers(0, 2), VALUE),
                        min_size=k if n else 0, max_size=k if n else 0))
    return steps, bad, draw(st.booleans())


def _samples(t_last: int, steps, bad, tones: bool, rng) -> tuple[np.ndarray, np.ndarray, int]:
    t = t_last + np.cumsum(np.asarray(steps, np.int64)) if steps else np.zeros(0, np.int64)
    ts = (t - T0).astype(float) * 1e-9
    x = rng.normal(0.0, 2e-8, (len(t), 3)) + np.array([2e-5, -1e-5, 4e-5])
    if tones:
        for f, a in zip(CFG.beacon.frequencies_hz, (3e-6, 2e-6, 1e-6), strict=True):
            x += a * np.sin(2 * np.pi * f * ts)[:, None]
    for i, j, v in bad:
        x[i, j] = v
    return t, x, int(t[-1]) if len(t) else t_last


def _check_fm(fm) -> None:
    v = fm.valid
    assert fm.b.shape[0] == len(fm.t_ns) == len(v)
    assert np.all(np.isfinite(fm.b[v])), "valid field measurement not finite"
    var = np.einsum("wnii->wni", fm.cov)[v]
    assert np.all(np.isfinite(var)) and np.all(var >= 0), "valid variance not finite / negative"


def _guard(fn, *args):
    """Run ``fn``; an EmfusionError is an allowed (clear) refusal, anything else fails."""
    try:
        return fn(*args)
    except EmfusionError:
        return None


OPS = st.lists(st.tuples(st.sampled_from(["imu", "mag", "mag", "mag", "hs", "flush"]), chunk()),
               min_size=1, max_size=12)


@SETTINGS
@given(ops=OPS, seed=st.integers(0, 2**16))
def test_field_frontend_random_streams(ops, seed):
    rng = np.random.default_rng(seed)
    fe = FieldFrontend(CFG, pre_s=2.0)
    t_mag = t_imu = T0
    hs_done = False
    for op, (steps, bad, tones) in ops:
        if op == "imu":
            t, x, t_imu = _samples(t_imu, steps, bad, False, rng)
            _guard(fe.push_imu, t, x * 1e4)  # gyro ~0.1-0.4 rad/s, with the bad values
        elif op == "mag":
            t, x, t_mag = _samples(t_mag, steps, bad, tones, rng)
            out = _guard(fe.push_mag, t, x)
            if out is not None:
                _check_fm(out)
        elif op == "hs" and not hs_done:
            hs = manual_handshake((0.8, 0.1, 0.0), max(t_mag, t_imu), yaw=0.3)
            out = _guard(fe.set_handshake, hs)
            hs_done = out is not None
            if out is not None:
                _check_fm(out)
        elif op == "flush":
            out = _guard(fe.flush)
            if out is not None:
                _check_fm(out)
    if not hs_done:
        out = _guard(fe.set_handshake, manual_handshake((0.8, 0.1, 0.0), t_mag, yaw=0.3))
        if out is not None:
            _check_fm(out)
    out = _guard(fe.flush)
    if out is not None:
        _check_fm(out)


@SETTINGS
@given(chunks=st.lists(chunk(200), min_size=1, max_size=8), seed=st.integers(0, 2**16),
       rotate=st.booleans())
def test_lockin_random_streams(chunks, seed, rotate):
    rng = np.random.default_rng(seed)
    lo = LockIn(CFG, t0_ns=T0, track=True)
    t_last = T0
    for steps, bad, tones in chunks:
        t, x, t_last = _samples(t_last, steps, bad, tones, rng)
        R = np.broadcast_to(np.eye(3), (len(t), 3, 3)) if rotate else None
        out = _guard(lo.push, t, x, R)
        if out is None:
            continue
        assert len(out) == len(t)
        v = out.valid
        assert np.all(np.isfinite(out.z[v])), "valid lock-in output not finite"
        assert np.all(np.isfinite(out.carrier_phase[v])) and np.all(np.isfinite(out.freq_hz[v]))


def test_bad_chunks_raise_dive_errors_naming_the_topic():
    import pytest

    from emfusion.errors import DiveError

    t = T0 + np.arange(10, dtype=np.int64) * DT
    for started in (False, True):
        fe = FieldFrontend(CFG, manual_handshake((0.8, 0.1, 0.0), T0, yaw=0.3) if started else None)
        with pytest.raises(DiveError, match=CFG.topics.mag):
            fe.push_mag(t, np.zeros((9, 3)))
        with pytest.raises(DiveError, match=CFG.topics.mag):
            fe.push_mag(t, np.zeros((10, 2)))
        with pytest.raises(DiveError, match=CFG.topics.imu):
            fe.push_imu(t, np.zeros((9, 3)))
        with pytest.raises(DiveError, match=CFG.topics.mag):
            fe.push_mag(np.array([np.nan]), np.zeros((1, 3)))
    with pytest.raises(DiveError, match="lock-in"):
        LockIn(CFG).push(t, np.zeros((10, 2)))
    # float stamps that are whole numbers are accepted (and rounded)
    assert len(LockIn(CFG).push(t.astype(float), np.zeros((10, 3)))) == 10


def test_handshake_with_no_gyro_samples_buffered():
    """Regression (found by the fuzz test): set_handshake with no IMU sample at all."""
    fe = FieldFrontend(CFG, pre_s=2.0)
    t = T0 + np.arange(2000, dtype=np.int64) * DT
    _, x, _ = _samples(T0 - DT, [DT] * 2000, [], True, np.random.default_rng(0))
    fe.push_mag(t[:400], x[:400])
    out = fe.set_handshake(manual_handshake((0.8, 0.1, 0.0), int(t[400]), yaw=0.3))
    parts = [out, fe.push_mag(t[400:], x[400:]), fe.flush()]
    assert sum(len(p) for p in parts) >= 15  # ~8 s after the handshake in 0.5 s windows
    for p in parts:
        _check_fm(p)


def test_push_after_flush():
    """Regression (found by the fuzz test): samples pushed after flush() in a later window
    crashed the demodulator (it solved its emptied buffer)."""
    fe = FieldFrontend(CFG, manual_handshake((0.8, 0.1, 0.0), T0, yaw=0.3))
    t = T0 + np.arange(400, dtype=np.int64) * DT
    _, x, _ = _samples(T0 - DT, [DT] * 400, [], True, np.random.default_rng(1))
    fe.push_mag(t[:150], x[:150])
    _check_fm(fe.flush())
    out = fe.push_mag(t[150:], x[150:])
    assert len(out) >= 1
    _check_fm(out)
