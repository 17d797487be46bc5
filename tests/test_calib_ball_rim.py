"""The ball's rim against what real chrome balls show inside it (issue #17).

Truths: analytic 1-D profiles (a blurred silhouette step with a stronger reflection edge inside),
and the simulator's ray-traced balls (``sim.calibration_views.render_hazard_ball_view``: its
``center_px``/``radius_px`` are the projection of the true sphere), with the world turned so that
the reflected horizon lies 1-2 px inside the lower rim, and a bright light at grazing angle.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
from printed_square import printed_quad, printed_square
from scipy.special import ndtr

from rig.calibration import ball_rim
from rig.calibration.ball import locate_ball
from rig.calibration.ball import self_check as ball_self_check
from rig.calibration.intrinsics import to_gray
from sim.calibration_rig import default_scene
from sim.calibration_views import BallHazards, _default_board, default_sensor, render_hazard_ball_view

SPEC = _default_board("mirror_ball")
# the simulated sensor's own inverse response, as the calibration's response step would give it
INV = default_sensor().response.inverse(np.arange(256) / 255.0)


def _profile(rim: float, inner_gap: float, inner_step: float, rho: float = 0.8, sigma: float = 0.5,
             noise: float = 0.6, seed: int = 0, n: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """n rays' profiles: background 150 outside ``rim``, the reflection (rho x 150) inside, and an
    inner edge ``inner_gap`` px inside the rim where the reflection steps up by ``inner_step``."""
    s = np.arange(-ball_rim.INNER, ball_rim.OUTER + 1e-9, ball_rim.STEP)
    clean = 150.0 + (rho - 1.0) * 150.0 * ndtr((rim - s) / sigma) + inner_step * ndtr((rim - inner_gap - s) / sigma)
    rng = np.random.default_rng(seed)
    return s, clean[None, :] + rng.normal(0.0, noise, (n, len(s)))


@pytest.mark.parametrize("gap,step", [(1.0, 80.0), (1.5, -60.0), (2.5, 120.0), (1.2, 0.0)])
def test_the_rim_is_the_outermost_darker_inside_edge_not_the_stronger_one_inside(gap, step):
    s, prof = _profile(0.4, gap, step)
    rim = ball_rim.locate_rim(s, prof, np.ones(len(prof), bool))
    assert rim.ok.mean() > 0.6  # the others found no rim, which is allowed; a wrong one is not
    # the strongest edge is the inner one (except for the plain rim): the rim is still found
    assert abs(np.median(rim.offset[rim.ok]) - 0.4) < 0.08
    assert np.all(rim.step[rim.ok] < 0)  # darker inside


@pytest.mark.parametrize("blur", [0.3, 0.5, 0.8])
def test_the_blur_is_measured_on_printed_edges(blur):
    # a dark square on white, box-filtered over 4 x 4 sub-samples (the pixel: variance 1/12) and
    # blurred: its edges' sigma is sqrt(blur^2 + 1/12), plus what the bilinear sampling that reads
    # both these edges and the rim adds (most at the sharpest)
    img, c = printed_square(blur, 20.0, 200.0, 0.5)
    ends = np.stack([c, np.roll(c, -1, axis=0)], axis=1)
    out = np.array([[0, -1], [1, 0], [0, 1], [-1, 0]], float)
    true = np.hypot(blur, np.sqrt(1 / 12))
    assert true - 0.03 < ball_rim.edge_blur(img, ends, out) < true + 0.15


@pytest.fixture(scope="module")
def hazard_views():
    """Four rigs: the reflected horizon 1 px and 1.5 px inside the lower rim, 2 px inside with a
    bright light 1.5 px inside the lower-left rim, and 3 px inside the upper rim with a light 2.6 px
    inside the upper right."""
    cases = [(2, BallHazards(reflectivity=0.8, horizon_inside_px=1.0)),
             (4, BallHazards(reflectivity=0.72, horizon_inside_px=1.5)),
             (5, BallHazards(reflectivity=0.86, horizon_inside_px=2.0, rim_light_inside_px=1.5)),
             # the horizon 3 px inside the upper rim, a light 2.6 px inside the upper right
             (12, BallHazards(reflectivity=0.75, horizon_inside_px=3.0, horizon_side_deg=270.0,
                              rim_light_inside_px=2.56, rim_light_side_deg=313.0))]
    out = []
    for seed, hz in cases:
        sc = default_scene(np.random.default_rng(seed))
        codes, truth = render_hazard_ball_view(sc, SPEC, hz, seed)
        out.append((sc, hz, codes, truth))
    return out


def test_the_simulated_horizon_lies_where_asked(hazard_views):
    # independent of the locator: along the lower radial, the image's strongest step is the
    # horizon's reflection, at the requested depth inside the true rim
    for _sc, hz, codes, truth in hazard_views[:2]:
        g = to_gray(codes).astype(float)
        c, r = np.asarray(truth["center_px"]), truth["radius_px"]
        t = np.arange(r - 6.0, r - 0.3, 0.05)
        u, v = np.full_like(t, c[0]), c[1] + t
        prof = g[np.floor(v).astype(int), np.round(u).astype(int)] * (1 - v % 1) + \
            g[np.floor(v).astype(int) + 1, np.round(u).astype(int)] * (v % 1)
        k = np.argmax(np.abs(np.gradient(prof)))
        assert abs((r - t[k]) - hz.horizon_inside_px) < 0.6


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_the_ball_is_located_to_a_seventh_of_a_pixel_past_the_reflected_horizon(hazard_views, k):
    sc, hz, codes, truth = hazard_views[k]
    res = locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV)
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert res.edge_rms_px < 0.5


def test_a_rim_pulled_in_along_one_side_is_caught_by_the_self_check():
    sc = default_scene(np.random.default_rng(1))
    codes, truth = render_hazard_ball_view(sc, SPEC, BallHazards(), 1)
    K, dist = sc.probe_cam.K, np.array(sc.probe_cam.distortion)
    clean = locate_ball(codes, SPEC, K, dist, inverse=INV)
    assert np.linalg.norm(clean.center_px - truth["center_px"]) < 0.15
    assert ball_self_check([clean]) == []
    # paint the background over the outer 1.5 px of the ball's lower quarter: its silhouette there
    # moves inwards, and so does a fit that follows it
    img = codes.copy()
    c, r = np.asarray(truth["center_px"]), truth["radius_px"]
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    rr = np.hypot(xx - c[0], yy - c[1])
    ang = np.degrees(np.arctan2(yy - c[1], xx - c[0]))
    band = (rr > r - 1.5) & (rr < r + 0.5) & (ang > 45) & (ang < 135)
    outside = (rr > r + 2.5) & (rr < r + 4.0) & (ang > 45) & (ang < 135)
    img[band] = np.median(img[outside], axis=0).astype(img.dtype)
    biased = locate_ball(img, SPEC, K, dist, inverse=INV)
    assert np.linalg.norm(biased.center_px - truth["center_px"]) > 0.3  # the case is biased ...
    problems = ball_self_check([biased])
    # ... and the check says so (the robust fit gives the painted quarter little weight, so the scatter it
    # leaves in the centre says it, if its own sector does not)
    assert problems and ("sector" in " ".join(problems) or "fix the centre only" in " ".join(problems))


def _rng_hazards(seed: int) -> BallHazards:
    # the randomised hazard cases of the #17 table (horizon 2-3 px inside, a light near the rim on even seeds)
    rng = np.random.default_rng(1000 + seed)
    hor = float(rng.choice([2.0, 2.5, 3.0]))
    side = float(rng.choice([90.0, 270.0, 0.0, 180.0, 45.0]))
    light = None if seed % 2 else float(rng.uniform(1.0, 3.0))
    refl = float(rng.uniform(0.7, 0.9))
    return BallHazards(reflectivity=refl, horizon_inside_px=hor, horizon_side_deg=side, rim_light_inside_px=light,
                       rim_light_side_deg=side + float(rng.uniform(-60, 60)))


def test_a_horizon_3px_inside_the_rim_is_not_taken_for_it():
    # the horizon 3 px inside the upper right rim of a 0.86-reflectivity ball: the profile-fit locator
    # this replaced had the radius 0.107 px small; in linear light, with the rim's step tied to its
    # background, it is within the targets (the self-check may still set such a view aside: the
    # horizon leaves its scatter in the centre's standard error, 0.027 px here)
    sc = default_scene(np.random.default_rng(17))
    codes, truth = render_hazard_ball_view(sc, SPEC, _rng_hazards(17), 17)
    res = locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV)
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert abs(res.reflectivity - _rng_hazards(17).reflectivity) < 0.04


@pytest.mark.parametrize("seed,hz", [
    (18, _rng_hazards(18)),
    (31, BallHazards(reflectivity=0.89, horizon_inside_px=3.0, horizon_side_deg=180.0)),
])
def test_a_horizon_3px_inside_a_high_reflectivity_ball_does_not_pull_the_rim_in(seed, hz):
    # chrome of reflectivity 0.87-0.89 (a rim step of 11-13% of the background) with the horizon 3 px inside
    # (and on seed 18 a light 1.9 px inside the lower right): fitting the horizon's edge alongside the rim
    # left the radius 0.111 and 0.148 px small; the rim fitted short of the edge is within the targets
    sc = default_scene(np.random.default_rng(seed))
    codes, truth = render_hazard_ball_view(sc, SPEC, hz, seed)
    res = locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV)
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1


def _located_hazard_view(seed: int, hz: BallHazards):
    """The rig of ``seed`` and one view of its ball with the hazards ``hz``, located: (result, truth)."""
    sc = default_scene(np.random.default_rng(seed))
    codes, truth = render_hazard_ball_view(sc, SPEC, hz, seed)
    return locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV), truth


def test_a_horizon_and_a_light_at_the_rim_of_a_brighter_ball_are_caught_by_the_self_check():
    # reflectivity 0.93 (a rim step of 7% of the background), the horizon 0.75 px inside the lower left and a
    # light 0.4 px inside the left: too near the rim to be told from it; the radius comes out 0.11 px small
    res, truth = _located_hazard_view(64, BallHazards(reflectivity=0.934, horizon_inside_px=0.75, horizon_side_deg=135.0,
                                                      rim_light_inside_px=0.43, rim_light_side_deg=175.5))
    # the case is off the targets ...
    assert abs(res.radius_px - truth["radius_px"]) > 0.1 or np.linalg.norm(res.center_px - truth["center_px"]) > 0.15
    problems = ball_self_check([res])
    assert problems and "fix the centre only" in " ".join(problems)   # ... and the check says so


@functools.lru_cache(maxsize=16)
def _benchmark_view(scene: int, view: int, distance: float = 1.0):
    """View ``view`` of the ball-hazard benchmark's set ``scene`` (its ball ``distance`` times as far),
    rendered once: (scene, hazards, codes, truth)."""
    from rig.benchmarks.ball_hazards import set_views

    sc, views = set_views(scene, view + 1, only=view, distance=distance)
    return (sc, *views[0])


def _located_benchmark_view(scene: int, view: int, distance: float = 1.0, spec=SPEC):
    """That view located with the board ``spec``: (result, hazards, truth)."""
    sc, hz, codes, truth = _benchmark_view(scene, view, distance)
    return locate_ball(codes, spec, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV), hz, truth


def _with_ball_offset(offset):
    """The default board with the ball's offset from its marker (m) set to ``offset``."""
    from dataclasses import replace

    return replace(SPEC, ball_marker=replace(SPEC.ball_marker, ball_offset_m=tuple(offset)))


def _twin_predictions(scene: int, view: int, distance: float) -> list[np.ndarray]:
    """The ball centres (px) the ball marker's two poses predict in that benchmark view."""
    from rig.calibration.ball import marker_poses
    from rig.calibration.outline_cone import project

    sc, _, codes, _ = _benchmark_view(scene, view, distance)
    K, dist = sc.probe_cam.K, np.array(sc.probe_cam.distortion)
    out = []
    for R, t, _ in marker_poses(codes, SPEC, K, dist):
        c = R @ np.asarray(SPEC.ball_marker.ball_offset_m) + t
        out.append(project((c / np.linalg.norm(c))[None], K, dist, "pinhole")[0])
    return out


def test_the_marker_pose_that_places_the_ball_where_it_is_found_is_the_one_checked():
    # benchmark view 300/0 with its ball 1.6 times as far (a 36 px radius, a metre away): the small marker's
    # two poses reproject its corners to 0.03 and 0.13 px, and the better-fitting one puts the ball 12.6 px
    # off and at a distance that predicts a 33.7 px radius, which the radius check (6%) took for an outline
    # inside the rim. The ball, located from it, lies in the other pose's direction: that one is checked
    res, _, truth = _located_benchmark_view(300, 0, 1.6)
    first, other = (np.linalg.norm(p - truth["center_px"]) for p in _twin_predictions(300, 0, 1.6))
    assert first > 10.0 and other < 3.0                                            # the ambiguity, in truth
    assert np.linalg.norm(res.predicted_center_px - truth["center_px"]) < 3.0
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert ball_self_check([res]) == []


def test_where_no_rim_is_found_round_one_marker_pose_the_other_is_searched():
    # view 306/2 at 1.6 times the distance: the better-fitting pose puts the centre 22 px off, beyond the
    # wide search, and the view was refused ("too little of the ball's rim stands out"); the other pose's
    # prediction (3 px off) finds the ball
    res, _, truth = _located_benchmark_view(306, 2, 1.6)
    assert np.linalg.norm(_twin_predictions(306, 2, 1.6)[0] - truth["center_px"]) > 15.0
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert not any("search" in w for w in res.warnings)


@pytest.mark.parametrize("scene,view", [(306, 0), (302, 2)])
def test_a_ball_offset_3cm_wrong_is_caught_by_the_self_check(scene, view):
    # the ball's offset from the marker 3 cm too long along the marker's x (0.13 m for 0.10): the prediction
    # lands about 20 px off a 40 px ball. View 306/0 is found all the same by the search twice as wide (the
    # operator is told of it) and the self-check names the offset, 20 px from the ball; in view 302/2 another
    # round edge near the prediction was taken for the rim, 21 px off the ball, and the rim's fit shows it
    res, _, truth = _located_benchmark_view(scene, view, 1.6, _with_ball_offset((0.13, 0.0, -0.02)))
    assert np.linalg.norm(res.predicted_center_px - truth["center_px"]) > 15.0
    found = ball_self_check([res])
    if scene == 306:
        assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
        assert abs(res.radius_px - truth["radius_px"]) < 0.1
        assert any("search 12 px wide" in w for w in res.warnings)
        assert "check ball_offset_m" in " ".join(found)
    else:
        assert np.linalg.norm(res.center_px - truth["center_px"]) > 15.0
        assert found


def test_a_first_outline_drawn_inside_and_sideways_is_searched_again_from_the_marker_s_prediction():
    # the horizon 0.75 px inside the lower rim of a 0.925 ball, a light 1.2 px inside the lower right: the
    # horizon's reflection deeper in is the strongest edge all round, and the wide search's outline lands
    # 4.3 px small and 2.9 px sideways (4.6 px from the marker's prediction); from it, and from the radius
    # the marker predicts round its centre, the outline stayed 2.9 and 1.0 px off. From the prediction the
    # rim is found, and the check still says the centre is less well fixed than it should be
    res, truth = _located_hazard_view(62, BallHazards(reflectivity=0.925, horizon_inside_px=0.75, horizon_side_deg=90.0,
                                                      rim_light_inside_px=1.2, rim_light_side_deg=45.0))
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert "fix the centre only" in " ".join(ball_self_check([res]))


def test_a_horizon_hugging_the_rim_all_round_does_not_hide_the_rim():
    # the horizon 0.5 px inside the right rim of a 0.897 ball: its reflection runs a few pixels inside the rim
    # all round, the strongest edges there, and the first outline lands 4 px inside, out of the rim search's
    # reach (from there alone the radius came out 2.6 px small); from the radius the marker predicts the rim
    # is found
    res, truth = _located_hazard_view(70, BallHazards(reflectivity=0.897, horizon_inside_px=0.5, horizon_side_deg=0.0))
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1


@pytest.mark.parametrize("scene,seed,rho", [(108, 1082, 0.8054385037680178), (105, 1051, 0.9205968860711318)])
def test_sky_behind_one_side_of_the_ball_and_ground_behind_the_other_leave_the_rim_in_place(scene, seed, rho):
    # the world upright behind the ball (no hazard placed): the backgrounds beside its rim come at two
    # levels (sky and ground), and one or two sectors between them (beside a window's reflection)
    # measure a low ratio. Only those and one level's sectors lie within a factor 2 of the median
    # level; the line of the ratio against the level, drawn through them, took its slope from those
    # few and gave the other level's bins the lowest ratio measured (0.49 on a 0.805 ball, 0.43 on a
    # 0.921 one): the radius came out 0.14-0.15 px small, the centre 0.16-0.21 px off, and the
    # self-check passed both
    sc = default_scene(np.random.default_rng(scene))
    codes, truth = render_hazard_ball_view(sc, SPEC, BallHazards(reflectivity=rho), seed)
    res = locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV)
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert abs(res.reflectivity - rho) < 0.03


def test_a_horizon_hugging_half_the_rim_inside_the_ratio_s_window_is_caught_by_the_self_check():
    # benchmark set 217, view 1: a 0.78 ball, the horizon 0.8 px inside its rim along the side where the
    # sky is behind it; there the reflection 1-2.5 px inside is the ground beyond the horizon, and those
    # sectors read a reflectivity of 0.10-0.22 against the sky (0.74-0.83 elsewhere). The median, 0.22,
    # took the horizon for the rim: radius 0.21 px small, centre 0.17 px off, and the other checks passed
    from rig.benchmarks.ball_hazards import set_views

    sc, views = set_views(217, 2, only=1)
    hz, codes, truth = views[0]
    res = locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV)
    assert abs(res.radius_px - truth["radius_px"]) > 0.1 or np.linalg.norm(res.center_px - truth["center_px"]) > 0.15
    assert res.reflectivity_spread > 0.3
    assert "reflectivity reads differently round the ball" in " ".join(ball_self_check([res]))


@pytest.mark.parametrize("scene,view", [(107, 0), (105, 0)])
def test_the_reflectivity_is_measured_near_the_rim_round_the_refined_outline(scene, view):
    # benchmark views 107/0 (a 0.82 ball, the horizon 2.6 px and a light 0.7 px inside) and 105/0 (a 0.92
    # ball, the horizon 1.2 px inside). The ratio's line, extrapolated from 2.5 px inside the rim, where
    # the sky brightening towards the horizon curves it, and measured round ball_rim's first outline,
    # read the reflectivity 0.040 and 0.026 low, and the radius came out 0.06 px small; from 2.1 px (1.3 px
    # past the blur), measured again round the silhouette's first fit: 0.005 high and 0.001 low, radius
    # within 0.01 px
    res, hz, truth = _located_benchmark_view(scene, view)
    assert abs(res.reflectivity - hz.reflectivity) < 0.015
    assert abs(res.radius_px - truth["radius_px"]) < 0.03
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.06


def test_a_wide_search_drawn_sideways_is_searched_again_from_the_marker_s_prediction():
    # benchmark view 307/2 with the ball 0.6 times as far (a 96 px radius): its bright sky reflected 1.6 px
    # inside the lower left of a rim whose own step is 8% of the background (a 0.92 ball) was the strongest
    # edge there, and the wide search's outline came out 10 px sideways of the marker's prediction (1.7 px
    # from the truth); the rim and silhouette fits from it stayed 10.5 px off (flagged by the self-check)
    res, _, truth = _located_benchmark_view(307, 2, 0.6)
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert not ball_self_check([res])
    assert any("found from the prediction" in w for w in res.warnings)   # the operator is told what happened


def test_a_wrong_ball_size_is_caught_by_the_radius_check(hazard_views):
    from dataclasses import replace

    sc, hz, codes, truth = hazard_views[1]
    wrong = replace(SPEC, ball_marker=replace(SPEC.ball_marker, ball_radius_m=SPEC.ball_marker.ball_radius_m * 1.12))
    res = locate_ball(codes, wrong, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=INV)
    problems = ball_self_check([res])
    assert problems and "marker predicts" in " ".join(problems)


def test_a_top_level_ball_marker_or_unknown_key_in_the_set_is_refused(tmp_path):
    import json

    from processing.errors import InputError
    from rig.calibration.calibration_set import load_set

    base = {"format": "lightrig-calibration-set", "version": 1, "board": SPEC.to_dict(), "views": {}}
    (tmp_path / "calibration_set.json").write_text(json.dumps(base))
    assert load_set(tmp_path).board.ball_marker.id == SPEC.ball_marker.id
    for extra, msg in (({"ball_marker": {"id": 7}}, "belongs under 'board'"), ({"bord": {}}, "unknown key 'bord'")):
        (tmp_path / "calibration_set.json").write_text(json.dumps({**base, **extra}))
        with pytest.raises(InputError, match=msg) as ei:
            load_set(tmp_path)
        assert "\n" not in str(ei.value)


def test_the_centre_s_limit_tightens_for_an_outline_of_fewer_bins():
    from rig.calibration.ball import CENTRE_SIGMA_PX, centre_sigma_limit

    assert centre_sigma_limit(90) == CENTRE_SIGMA_PX == centre_sigma_limit(180)
    assert centre_sigma_limit(60) == pytest.approx(CENTRE_SIGMA_PX * (2 / 3) ** 0.5)
    assert 0 < centre_sigma_limit(0) < centre_sigma_limit(36)


@pytest.mark.parametrize("scene,view", [(301, 0), (307, 4)])
def test_a_small_bright_ball_off_the_targets_is_caught(scene, view):
    # views of a 0.944 and a 0.92 ball at 1.6 times the distance (40 and 36 px; outlines of 60 bins) with a
    # horizon 2-3 px inside the rim: the centre came out 0.24 and 0.15 px off with standard errors of 0.034,
    # under the 0.04 px limit, and passed. With the limit tightened for fewer bins, a view off the targets
    # is flagged
    res, _, truth = _located_benchmark_view(scene, view, 1.6)
    off = np.linalg.norm(res.center_px - truth["center_px"]) > 0.15 or abs(res.radius_px - truth["radius_px"]) > 0.1
    assert res.edges_searched == 60
    assert not off or ball_self_check([res])


def test_an_offset_that_puts_the_ball_behind_the_camera_is_one_line_of_guidance():
    # 5 m out of the marker's face, towards the camera and past it, under either of the marker's poses
    from rig.calibration.board import CalibrationError

    with pytest.raises(CalibrationError, match="places the ball behind the camera: check .*ball_offset_m"):
        _located_benchmark_view(300, 0, 1.0, _with_ball_offset((0.1, 0.0, 5.0)))


def test_the_marker_s_corners_are_where_its_edges_meet_in_linear_light():
    # a tilted, foreshortened square, and corners to start from that lie 0.4 px inside it and askew (as OpenCV's,
    # refined on codes a response curve has bent, read a dark square smaller): the refined corners are the true ones
    from rig.calibration.ball import refined_marker_corners

    true = np.array([[31.3, 28.6], [86.1, 35.2], [80.7, 91.9], [27.4, 84.05]])
    lin = printed_quad(true)
    centre = true.mean(axis=0)
    start = true + 0.4 * (centre - true) / np.linalg.norm(centre - true, axis=1, keepdims=True)
    start += np.array([[0.15, -0.1], [-0.2, 0.05], [0.1, 0.2], [-0.05, -0.15]])
    got = refined_marker_corners(lin, np.ones(lin.shape, bool), start)
    assert np.max(np.linalg.norm(got - true, axis=1)) < 0.03
    assert np.max(np.linalg.norm(start - true, axis=1)) > 0.4


def test_a_marker_edge_that_cannot_be_fitted_leaves_opencv_s_corners():
    from rig.calibration.ball import refined_marker_corners

    true = np.array([[31.3, 28.6], [86.1, 35.2], [80.7, 91.9], [27.4, 84.05]])
    lin = printed_quad(true)
    usable = np.ones(lin.shape, bool)
    usable[:, 75:] = False   # the right-hand edge saturated
    start = true + 0.2
    assert np.array_equal(refined_marker_corners(lin, usable, start), start)


@pytest.mark.parametrize("configured", [(0.1, 0.0, -0.02), (0.11, 0.005, -0.02)])
def test_the_views_measure_the_ball_s_offset_from_its_marker(configured):
    # benchmark set 202 (a 60 px ball): its five views place the ball where the simulator put it beside the
    # marker (ball_offset_m of the default board), whether the board says so or says 1.1 cm otherwise
    from rig.calibration.ball import measured_offset

    found = [_located_benchmark_view(202, v, 1.0, _with_ball_offset(configured))[0] for v in range(5)]
    offset, spread = measured_offset(found)
    assert np.linalg.norm(offset - np.asarray(SPEC.ball_marker.ball_offset_m)) < 0.002
    assert spread < 0.003


def test_a_ball_view_that_went_through_jpeg_fails_the_self_check_with_what_to_do():
    # q90 put 18 of 50 views at 1x off the targets (radius up to +0.33 px), 7 of them past every other
    # line of the check; the same view saved losslessly carries no such line
    from benchmarks.ball_hazards import degrade

    sc, _, codes, _ = _benchmark_view(202, 0)
    K, dist = sc.probe_cam.K, np.array(sc.probe_cam.distortion)
    kept = locate_ball(codes, SPEC, K, dist, inverse=INV, name="kept")
    lossy = locate_ball(degrade(codes, jpeg=90), SPEC, K, dist, inverse=INV, name="lossy")
    assert kept.jpeg_ratio > 0.9 and not any("JPEG" in p for p in ball_self_check([kept]))
    assert lossy.jpeg_ratio < 0.8
    lines = [p for p in ball_self_check([lossy]) if "JPEG" in p]
    assert len(lines) == 1 and "losslessly" in lines[0] and lines[0].startswith("lossy:")


def test_a_soft_ball_view_fails_the_self_check_with_what_to_do():
    # a defocused lens's 1.5 px disk (in linear light) on top of the view's own blur: the marker's
    # edges then measure about 1.06 px against 0.35 as rendered
    from benchmarks.ball_hazards import degrade

    sc, _, codes, _ = _benchmark_view(202, 0)
    K, dist = sc.probe_cam.K, np.array(sc.probe_cam.distortion)
    sharp = locate_ball(codes, SPEC, K, dist, inverse=INV, name="sharp")
    soft = locate_ball(degrade(codes, defocus_px=1.5), SPEC, K, dist, inverse=INV, name="soft")
    assert sharp.blur_px < 0.5 and not any("soft" in p for p in ball_self_check([sharp]))
    assert 0.95 < soft.blur_px < 1.2
    lines = [p for p in ball_self_check([soft]) if "soft" in p]
    assert len(lines) == 1 and "focus" in lines[0]
