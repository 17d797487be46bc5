import numpy as np
import pytest

from processing.sphere import cubemap, equirect


def test_texel_solid_angles_sum_to_four_pi():
    for n in (1, 7, 64):
        assert 6 * cubemap.texel_solid_angle(n).sum() == pytest.approx(4 * np.pi, rel=1e-12)


def test_gl_major_axis_table():
    d = cubemap.directions(2)
    # the face centres look along their axes
    for f, axis in enumerate([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]):
        c = d[f].reshape(-1, 3).mean(0)
        assert np.allclose(c / np.linalg.norm(c), axis)
    # +Z face: column index grows towards +X, row index grows towards -Y (row 0 = top)
    assert d[4, 0, 1, 0] > d[4, 0, 0, 0] and d[4, 1, 0, 1] < d[4, 0, 0, 1]


def test_face_lookup_inverts_directions():
    d = cubemap.directions(9)
    face, s, t = cubemap.face_and_coords(d)
    c = (2 * np.arange(9) + 1) / 9 - 1
    assert (face == np.arange(6)[:, None, None]).all()
    assert np.allclose(s, c[None, None, :]) and np.allclose(t, c[None, :, None])


def test_roundtrip_of_a_smooth_map():
    d = equirect.directions(64)
    img = (1.5 + d @ np.array([0.3, 0.8, -0.4]))[..., None] * np.array([1.0, 0.8, 0.6])
    cube = cubemap.from_equirect(img.astype(np.float32), 48)
    back = cubemap.to_equirect(cube, 64)
    assert np.abs(back - img).max() < 0.01


def test_flux_preserved():
    rng = np.random.default_rng(0)
    img = (rng.random((64, 128, 3)) ** 2).astype(np.float32)
    cube = cubemap.from_equirect(img, 32, supersample=4)
    f_eq = (img * equirect.solid_angle(64)[..., None]).sum((0, 1))
    f_cu = (cube * cubemap.texel_solid_angle(32)[None, ..., None]).sum((0, 1, 2))
    assert np.allclose(f_cu, f_eq, rtol=0.01)


def test_against_skylibs_oracle():
    # skylibs (test-only oracle): its latlong convention is ours; its cube is a 3 x 4 cross with its
    # own face orientation, so compare by direction: our texel vs skylibs' cube sampled there.
    envmap = pytest.importorskip("envmap", reason="skylibs not installed (pip install skylibs)")
    d = equirect.directions(64)
    img = np.stack([1 + d[..., 0], 1 + d[..., 1], 1 + 0.5 * d[..., 2]], axis=-1).astype(np.float64)
    e = envmap.EnvironmentMap(img.copy(), "latlong")
    sky_cube = e.copy().convertTo("cube", 64).data
    ours = cubemap.from_equirect(img.astype(np.float32), 64, supersample=1)
    dirs = cubemap.directions(64).reshape(-1, 3)
    u, v = envmap.projections.world2cube(dirs[:, 0], dirs[:, 1], dirs[:, 2])
    rows = np.clip((v * sky_cube.shape[0]).astype(int), 0, sky_cube.shape[0] - 1)
    cols = np.clip((u * sky_cube.shape[1]).astype(int), 0, sky_cube.shape[1] - 1)
    theirs = sky_cube[rows, cols]
    err = np.abs(ours.reshape(-1, 3) - theirs)
    assert np.median(err) < 0.02 and np.percentile(err, 99) < 0.06
