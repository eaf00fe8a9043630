"""Reference profiles: interpolation, steps, preview, unit conversion, validation."""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.profiles import ProfileError, list_profiles, load_profile, profile_from_dict
from dfls_ros.units import KGF


def test_shipped_profiles_load():
    names = list_profiles()
    assert {"takeoff_preparation", "steps_up_down", "hover_hold"} <= set(names)
    for n in names:
        p = load_profile(n)
        assert p.duration_s > 0
        assert np.all(np.isfinite(p.values(np.linspace(0, p.duration_s, 50))))


def test_takeoff_profile_matches_paper_shape():
    p = load_profile("takeoff_preparation")
    assert p.value(0.0)[0] == pytest.approx(10 * KGF)
    assert p.value(10.0)[0] == pytest.approx(80 * KGF)  # hover by step 100 at 0.1 s
    assert p.value(6.0)[0] == pytest.approx(45 * KGF)  # linear part of the ramp
    assert p.value(2.0)[0] == pytest.approx(10 * KGF)  # blended corner starts at 2 s
    assert 10 * KGF < p.value(2.2)[0] < 10.3 * KGF
    assert p.value(12.0)[1] == pytest.approx(0.82)
    assert p.value(20.0) == pytest.approx((80 * KGF, 1.0))
    assert p.value(1e6) == pytest.approx((80 * KGF, 1.0))  # held after the last breakpoint


def test_kgf_and_newton_give_same_profile():
    a = profile_from_dict({"thrust_kgf": [[0, 10], [5, 20]], "lambda": [[0, 1.0]]})
    b = profile_from_dict({"thrust_n": [[0, 10 * KGF], [5, 20 * KGF]], "lambda": [[0, 1.0]]})
    ts = np.linspace(-1, 7, 33)
    np.testing.assert_allclose(a.values(ts), b.values(ts))


def test_step_and_preview():
    p = profile_from_dict(
        {"thrust_n": [[0, 100], [1, 100], [1, 200]], "lambda": [[0, 0.9], [2, 1.1]]}
    )
    assert p.value(0.999)[0] == pytest.approx(100)
    assert p.value(1.0)[0] == pytest.approx(200)  # the later breakpoint applies at the step
    prev = p.preview(0.8, 3, 0.1)
    assert prev.shape == (3, 2)
    np.testing.assert_allclose(prev[:, 0], [100, 200, 200])
    np.testing.assert_allclose(prev[:, 1], [0.99, 1.0, 1.01])
    for t in (0.3, 1.7):
        np.testing.assert_allclose(p.values([t])[0], p.value(t))


@pytest.mark.parametrize(
    "data, match",
    [
        ({"lambda": [[0, 1]]}, "exactly one of"),
        ({"thrust_n": [[0, 1]], "thrust_kgf": [[0, 1]], "lambda": [[0, 1]]}, "exactly one of"),
        ({"thrust_n": [[0, 100]]}, "missing 'lambda'"),
        ({"thrust_n": [[1, 100], [0, 200]], "lambda": [[0, 1]]}, "non-decreasing"),
        ({"thrust_n": [[0, "x"]], "lambda": [[0, 1]]}, "not numeric"),
        ({"thrust_n": [[0, float("nan")]], "lambda": [[0, 1]]}, "not finite"),
        ({"thrust_n": [[0, -5]], "lambda": [[0, 1]]}, "thrust values"),
        ({"thrust_n": [[0, 5]], "lambda": [[0, 7]]}, "lambda values"),
        ({"thrust_n": [[0, 5]], "lambda": [[0, 1]], "bogus": 1}, "unknown keys"),
        ({"thrust_n": [0, 5], "lambda": [[0, 1]]}, r"pair \[t, value\]"),
        ({"thrust_n": [[0, 5]], "lambda": [[0, 1]], "duration_s": -1}, "duration_s"),
        (
            {"thrust_n": [[0, 5]], "lambda": [[0, 1]], "duration_s": 3,
             "disturbances": [{"kind": "wind", "t_s": 1}]},
            "kind must be",
        ),
    ],
)
def test_validation_errors_are_clear(data, match):
    with pytest.raises(ProfileError, match=match):
        profile_from_dict(data, source="bad.yaml")


def test_new_profile_is_one_file(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("thrust_kgf: [[0, 20], [4, 40]]\nlambda: [[0, 0.95]]\n"
                 "disturbances:\n  - {kind: thrust_output, t_s: 2, value_kgf: -1}\n")
    p = load_profile(f)
    assert p.name == "mine" and p.duration_s == pytest.approx(4.0)
    assert p.disturbance_value("thrust_output", 1.0) is None
    assert p.disturbance_value("thrust_output", 3.0) == pytest.approx(-KGF)
    with pytest.raises(FileNotFoundError, match="takeoff_preparation"):
        load_profile("no_such_profile")


def test_smoothing_is_the_exact_moving_average():
    raw = {"thrust_n": [[0, 100], [2, 100], [5, 400], [5, 300]], "lambda": [[0, 1.0]],
           "duration_s": 8}
    sharp = profile_from_dict(raw)
    smooth = profile_from_dict({**raw, "smooth_s": {"thrust": 1.0}})
    for t in (0.3, 1.6, 2.0, 2.4, 4.7, 5.0, 5.3, 7.0):
        s = np.linspace(t - 0.5, t + 0.5, 20001)
        expect = np.trapezoid(sharp.values(s)[:, 0], s)  # numerical moving average
        assert smooth.value(t)[0] == pytest.approx(expect, abs=0.02)
    assert smooth.value(7.0) == pytest.approx(sharp.value(7.0))  # far from corners: unchanged
    assert smooth.smooth_s == (1.0, 0.0)
    with pytest.raises(ProfileError, match="smooth_s"):
        profile_from_dict({**raw, "smooth_s": -1})
