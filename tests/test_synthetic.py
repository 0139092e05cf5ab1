"""Tests for the synthetic pedestrian IMU generator (targets/data/synthetic*.py)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import cumulative_trapezoid

from core.errors import ConfigError
from targets.data.recording import RATE_HZ, WINDOW
from targets.data.synthetic import SyntheticConfig, _generate_with_truth, generate

G = 9.80665
NO_ERRORS = dict(accel_noise_std=0.0, gyro_noise_std=0.0, accel_bias_std=0.0, gyro_bias_std=0.0,
                 scale_std=0.0, misalign_deg=0.0, accel_drift_std=0.0, gyro_drift_std=0.0,
                 yaw_drift_deg_per_min=(0.0, 0.0), yaw_jitter_deg=0.0, tilt_error_deg=0.0)


def window_velocity(rec) -> np.ndarray:
    """RoNIN target for every start index: (pos[j+200] - pos[j]) / dt, (N - 200, 2)."""
    dt = rec.ts[WINDOW:] - rec.ts[:-WINDOW]
    return (rec.pos[WINDOW:] - rec.pos[:-WINDOW]) / dt[:, None]  # (N-200, 2) / (N-200, 1)


@pytest.fixture(scope="module")
def population():
    cfg = SyntheticConfig(n_subjects=8, recordings_per_subject=4, duration_s=120.0)
    return _generate_with_truth(cfg, rng=np.random.default_rng(7))


def test_same_seed_same_output_and_different_seed_differs():
    cfg = SyntheticConfig(n_subjects=2, recordings_per_subject=2, duration_s=20.0)
    a = generate(cfg, rng=np.random.default_rng(3))
    b = generate(cfg, rng=np.random.default_rng(3))
    c = generate(cfg, rng=np.random.default_rng(4))
    for x, y in zip(a, b, strict=True):
        assert x.name == y.name and x.placement == y.placement
        np.testing.assert_array_equal(x.feat, y.feat)
        np.testing.assert_array_equal(x.pos, y.pos)
        np.testing.assert_array_equal(x.ts, y.ts)
    assert not np.allclose(a[0].feat, c[0].feat)
    assert not np.allclose(a[0].pos, c[0].pos)


def test_adding_subjects_or_recordings_keeps_earlier_ones():
    small = generate(SyntheticConfig(n_subjects=2, recordings_per_subject=1, duration_s=10.0),
                     rng=np.random.default_rng(5))
    big = generate(SyntheticConfig(n_subjects=3, recordings_per_subject=2, duration_s=10.0),
                   rng=np.random.default_rng(5))
    by_name = {r.name: r for r in big}
    for rec in small:
        np.testing.assert_array_equal(rec.feat, by_name[rec.name].feat)
        np.testing.assert_array_equal(rec.pos, by_name[rec.name].pos)


def test_shapes_names_dtypes_and_rate(population):
    assert len(population) == 32
    names = [rec.name for rec, _ in population]
    assert names[:5] == ["s00_r0", "s00_r1", "s00_r2", "s00_r3", "s01_r0"]
    assert len(set(names)) == 32
    for rec, _ in population:
        n = int(120.0 * RATE_HZ)
        assert rec.feat.shape == (n, 6) and rec.feat.dtype == np.float32
        assert rec.pos.shape == (n, 2) and rec.pos.dtype == np.float64
        assert np.isfinite(rec.feat).all() and np.isfinite(rec.pos).all()
        np.testing.assert_allclose(np.diff(rec.ts), 1.0 / RATE_HZ, rtol=1e-6)
        assert rec.name.startswith(rec.subject + "_")
    # each subject's 4 recordings cover the 4 placements (cycled from a random start)
    for s in range(8):
        assert {rec.placement for rec, _ in population[4 * s: 4 * s + 4]} == {
            "handheld", "pocket", "bag", "body"}


def test_gravity_on_plus_z(population):
    for rec, _ in population:
        assert abs(rec.feat[:, 5].mean() - G) < 0.3, rec.name
        assert abs(rec.feat[:, 3].mean()) < 0.3 and abs(rec.feat[:, 4].mean()) < 0.3


def test_speeds_plausible_and_stops_present(population):
    speeds = np.concatenate([np.linalg.norm(window_velocity(r), axis=1) for r, _ in population])  # (sum W,)
    assert np.mean(speeds <= 2.2) > 0.99
    assert speeds.max() < 2.5
    stop_frac = np.mean(speeds < 0.1)
    assert 0.02 < stop_frac < 0.25, stop_frac
    with_stop = sum(np.any(np.linalg.norm(window_velocity(r), axis=1) < 0.1) for r, _ in population)
    assert with_stop >= len(population) // 2
    assert 1.0 < np.median(speeds) < 1.6


def test_turns_present(population):
    turned = 0
    for rec, _ in population:
        v = window_velocity(rec)[::20]
        moving = np.linalg.norm(v, axis=1) > 0.5
        heading = np.unwrap(np.arctan2(v[moving, 1], v[moving, 0]))
        lag = 100  # samples are 0.1 s apart: the largest heading change within ~10 s of walking
        change = np.abs(heading[lag:] - heading[:-lag]).max()
        turned += np.rad2deg(change) > 60
    assert turned >= 0.9 * len(population)


def test_estimated_frame_has_small_nonzero_drift(population):
    finals = []
    for rec, truth in population:
        yaw = np.rad2deg(truth.yaw_err)
        assert yaw[0] == 0.0  # aligned to the ground truth at t0, like RoNIN
        assert np.abs(yaw).max() < 8.0  # <= 3 deg/min for 2 min plus jitter
        assert np.rad2deg(truth.tilt_err).max() < 2.5
        finals.append(abs(yaw[-1]))
        # features = R_err @ (true-frame features): horizontal accel is rotated by the yaw error
        c, s = np.cos(truth.yaw_err), np.sin(truth.yaw_err)
        ax, ay = truth.feat_true[:, 3], truth.feat_true[:, 4]
        rotated = np.stack([c * ax - s * ay, s * ax + c * ay], axis=1)  # 2 x (N,) -> (N, 2)
        tilt_leak = np.sin(truth.tilt_err.max()) * np.linalg.norm(truth.feat_true[:, 3:], axis=1).max()
        assert np.abs(rotated - rec.feat[:, 3:5]).max() < tilt_leak + 1e-3
    assert np.median(finals) > 0.5  # 0.5-3 deg/min over 2 minutes


def test_physics_consistent_without_sensor_errors():
    cfg = SyntheticConfig(n_subjects=1, recordings_per_subject=4, duration_s=30.0, **NO_ERRORS)
    for rec, truth in _generate_with_truth(cfg, rng=np.random.default_rng(11)):
        f = rec.feat.astype(np.float64)
        v_dev = np.gradient(truth.device_pos, 1.0 / RATE_HZ, axis=0)
        # specific force minus gravity integrates to the device velocity (sign and frame check)
        v_int = v_dev[0] + cumulative_trapezoid(f[:, 3:] - [0, 0, G], dx=1 / RATE_HZ, axis=0, initial=0)
        assert np.abs(v_int - v_dev).max() < 0.03, rec.placement
        if rec.placement == "body":  # rigid with the trunk: world yaw rate integrates to the heading
            yaw = cumulative_trapezoid(f[:, 2], dx=1 / RATE_HZ, initial=0)
            dh = truth.heading - truth.heading[0]
            assert np.rad2deg(np.abs(yaw - dh).max()) < 12.0


def test_placement_magnitudes(population):
    """Reference 6.3 sanity targets: handheld accel ~0.7-0.9 m/s^2, pocket larger than handheld."""
    acc_std, gyro_std = {}, {}
    for rec, _ in population:
        f = rec.feat.astype(np.float64)
        acc_std.setdefault(rec.placement, []).append(np.sqrt(np.mean(np.var(f[:, 3:], axis=0))))
        gyro_std.setdefault(rec.placement, []).append(np.sqrt(np.mean(np.var(f[:, :3], axis=0))))
    hand_acc = np.mean(acc_std["handheld"])
    assert 0.4 < hand_acc < 1.5, hand_acc
    assert np.mean(acc_std["pocket"]) > hand_acc
    assert np.mean(gyro_std["pocket"]) > 2 * np.mean(gyro_std["handheld"])


def _cadence_at_reference_speed(rec, v_ref: float = 1.2) -> float:
    """Per-recording cadence feature: the dominant vertical-accel frequency in the step band of each
    walking 6-s segment, normalised to 1.2 m/s with f ~ v^0.5 (speed from positions), median."""
    az = rec.feat[:, 5].astype(np.float64)
    speed = np.linalg.norm(window_velocity(rec), axis=1)
    seg = int(6 * RATE_HZ)
    starts = [i for i in range(0, len(az) - seg + 1, seg // 4) if speed[i:i + seg - WINDOW].min() > 0.5]
    x = np.stack([az[i:i + seg] - az[i:i + seg].mean() for i in starts]) * np.hanning(seg)  # (K, seg)
    spec = np.abs(np.fft.rfft(x, n=16 * seg, axis=1))  # (K, 8 seg + 1), zero-padded
    freq = np.fft.rfftfreq(16 * seg, 1.0 / RATE_HZ)
    band = (freq > 1.4) & (freq < 2.5)  # the step frequency; excludes f/2 and 2f
    peak = freq[band][np.argmax(spec[:, band], axis=1)]  # (K,)
    v_seg = np.array([speed[i:i + seg - WINDOW].mean() for i in starts])  # (K,)
    return float(np.median(peak * (v_ref / v_seg) ** 0.5))


def _between_within_ratio(recs, per_subject: int) -> float:
    x = np.array([_cadence_at_reference_speed(r) for r in recs]).reshape(-1, per_subject)  # (S, R)
    return float(x.mean(axis=1).var(ddof=1) / x.var(axis=1, ddof=1).mean())


def test_identity_strength_controls_subject_specificity():
    # the step-band peak estimator is for trunk-like placements (the pocket's stride harmonics fool it)
    ratios = {}
    for s in (0.0, 0.8, 1.0):
        cfg = SyntheticConfig(n_subjects=10, recordings_per_subject=3, duration_s=40.0, identity_strength=s,
                              placements=("handheld", "body", "bag"))
        ratios[s] = _between_within_ratio(generate(cfg, rng=np.random.default_rng(2)), 3)
    assert ratios[0.0] < 2.0, ratios  # about 1/3 when subjects carry no identity (3 per subject)
    assert ratios[0.0] < ratios[0.8] < ratios[1.0], ratios
    assert ratios[1.0] > 3.0 * ratios[0.0] and ratios[1.0] > 3.0, ratios


def test_config_validation_names_bad_value():
    with pytest.raises(ConfigError, match="identity_strength=1.5"):
        SyntheticConfig(identity_strength=1.5)
    with pytest.raises(ConfigError, match="placements='car'"):
        SyntheticConfig(placements=("handheld", "car"))
    with pytest.raises(ConfigError, match="duration_s"):
        SyntheticConfig(duration_s=1.0)
    with pytest.raises(ConfigError, match="accel_noise_std"):
        SyntheticConfig(accel_noise_std=-1.0)
    with pytest.raises(ConfigError, match="yaw_drift_deg_per_min"):
        SyntheticConfig(yaw_drift_deg_per_min=(3.0, 1.0))
    with pytest.raises(ConfigError, match="unknown key"):
        SyntheticConfig.from_dict({"n_subject": 3})
    assert SyntheticConfig.from_dict(SyntheticConfig().to_dict()) == SyntheticConfig()


def test_generate_makes_every_subjects_recordings():
    # (its speed is no test's business: a wall-clock bound fails on a loaded machine and passes a slow
    # generator on a fast one; a speed target would be a ratio in bench/)
    recs = generate(SyntheticConfig(n_subjects=12, recordings_per_subject=4, duration_s=10.0),
                    rng=np.random.default_rng(0))
    assert len(recs) == 48 and len({r.name for r in recs}) == 48
    subjects = [r.subject for r in recs]
    assert len(set(subjects)) == 12 and all(subjects.count(s) == 4 for s in set(subjects))
    assert all(len(r.ts) == round(10.0 * RATE_HZ) for r in recs)
