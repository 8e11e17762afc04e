"""Eq. 3 and the embedded plausibility backend on synthetic videos with known defects."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.plausibility.embedded import (
    EmbeddedPlausibility,
    EmbeddedPlausibilityConfig,
    linear_extrapolation_weights,
)
from pipeline.plausibility.eq3 import cosine_discrepancy, s_vis_from_latents
from tests.perception import _synth as S

T = 48


@pytest.fixture(scope="module")
def videos():
    bg = S.Texture(1)
    a = S.Shape("disc", (100, 110), 22, 5)
    b = S.Shape("square", (220, 150), 18, 9)
    path = S.smooth_path(T, velocity=(2.0, 0.5))
    p2 = S.smooth_path(T, velocity=(-0.5, -1.5), accel=(0.01, 0.02))
    ones = np.ones((T, 2))

    def R(**kw):
        return S.render(bg, [a, b], **kw)

    jump = path.copy()
    jump[24:] += (25, -15)
    present = np.ones(T, bool)
    present[24:] = False
    amp = 0.4 * np.arange(T) / (T - 1)  # a morph whose amplitude grows over the video
    phase = 2 * np.pi * np.arange(T) / 12
    morph = np.stack([1 + amp * np.sin(phase), 1 - amp * np.sin(phase)], 1)
    return {
        "clean": R(offsets=[path, p2]),
        "teleport": R(offsets=[jump, p2]),
        "disappear": R(offsets=[path, p2], present=[present, np.ones(T, bool)]),
        "deform": R(offsets=[path, p2], scales=[morph, ones]),
        "static": R(offsets=[np.zeros((T, 2)), np.zeros((T, 2))]),
    }


def test_eq3_is_zero_when_prediction_equals_target():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(3, 5, 17))
    s_vis, per_anchor = s_vis_from_latents(z, z.copy())
    assert per_anchor.shape == (3, 5)
    np.testing.assert_allclose(s_vis, 0.0, atol=1e-12)
    np.testing.assert_allclose(cosine_discrepancy(z, -z), 2.0)
    np.testing.assert_allclose(cosine_discrepancy(z, 3.0 * z), 0.0, atol=1e-12)
    assert cosine_discrepancy(np.zeros(4), np.zeros(4)) == 0.0
    assert cosine_discrepancy(np.zeros(4), np.ones(4)) == 1.0


def test_linear_predictor_is_exact_on_lines():
    Wt = linear_extrapolation_weights(8, 4)
    t = np.arange(12, dtype=float)
    f = 3.0 - 0.5 * t
    np.testing.assert_allclose(Wt @ f[:8], f[8:], atol=1e-12)
    np.testing.assert_allclose(Wt.sum(1), 1.0)


def test_defects_score_higher_than_clean_motion(videos):
    names = list(videos)
    plaus = EmbeddedPlausibility().score(S.rollout_set([videos[n] for n in names]), None)
    s = dict(zip(names, plaus.s_vis))
    assert plaus.backend == "embedded:fixed-features+linear-predictor"
    assert plaus.context == 8 and plaus.predict == 4
    assert plaus.per_anchor.shape == (len(names), len(plaus.anchors))
    assert plaus.anchors[0] == 7 and plaus.anchors[-1] <= T - 4 - 1
    assert s["static"] == pytest.approx(0.0, abs=1e-6)
    for bad in ("teleport", "disappear", "deform"):
        assert s[bad] > 1.3 * s["clean"], (bad, s)
    # The teleport shows where it happens: the worst anchor predicts across frame 24.
    worst = plaus.anchors[np.argmax(plaus.per_anchor[names.index("teleport")])]
    assert 24 - 4 <= worst < 24


def test_scores_are_deterministic_and_seeded(videos):
    rs = S.rollout_set([videos["clean"], videos["teleport"]])
    a = EmbeddedPlausibility().score(rs, None)
    b = EmbeddedPlausibility().score(rs, None)
    np.testing.assert_array_equal(a.s_vis, b.s_vis)
    c = EmbeddedPlausibility(EmbeddedPlausibilityConfig(seed=1)).score(rs, None)
    assert not np.array_equal(a.s_vis, c.s_vis)


def test_input_checks(videos):
    with pytest.raises(ValueError, match="at least C \\+ M = 12 frames"):
        EmbeddedPlausibility().score(S.rollout_set([videos["clean"][:10]]), None)
    with pytest.raises(ValueError, match="rollout 1 has 30 frames"):
        EmbeddedPlausibility().score(S.rollout_set([videos["clean"], videos["clean"][:30]]), None)
    with pytest.raises(ValueError, match="context"):
        EmbeddedPlausibility(EmbeddedPlausibilityConfig(context=1))
