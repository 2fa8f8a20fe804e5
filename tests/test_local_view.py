"""Local view cells: template extraction, matching semantics, pruning exactness; visual odometry."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_ratslam.ratslam import LocalViewCells, RatSLAMConfig, VisualOdometry, local_view

pytestmark = pytest.mark.usefixtures("backend")  # numba kernels and tensor path alike


def _smooth_image(g: torch.Generator, h: int = 32, w: int = 128) -> torch.Tensor:
    """Random image with structure at several scales (uint8)."""
    coarse = torch.rand(1, 1, 4, 16, generator=g)
    img = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)[0, 0]
    img = 0.7 * img + 0.3 * torch.rand(h, w, generator=g)
    return (img * 255).to(torch.uint8)


def _wrap(a: float) -> float:
    """``a`` wrapped to (-pi, pi]."""
    r = math.remainder(a, 2 * math.pi)
    return r + 2 * math.pi if r <= -math.pi else r


def _offset_errors(cur: torch.Tensor, tmpl: torch.Tensor, lv: LocalViewCells, profile: bool = False):
    """Mean absolute error at every offset of ``lv.offsets`` (a list), by index arithmetic: panoramic
    ``current[c]`` against ``template[(c + o) mod X]`` ("ccw", OpenRatSLAM) or ``current[(c + o) mod X]``
    against ``template[c]`` ("cw"); otherwise current columns ``[S, X - S)`` against template columns
    ``[o, o + X - 2S)``. ``profile``: compare the column means instead (the column lower bound)."""
    c = lv.config
    tx = c.template_x_size
    if profile:
        cur, tmpl = cur.mean(0, keepdim=True), tmpl.mean(0, keepdim=True)
    offs = torch.tensor(lv.offsets.tolist())
    if c.vt_panoramic:
        idx = (torch.arange(tx)[None, :] + offs[:, None]) % tx  # (n_off, X): (c + o) mod X
        if c.vt_panoramic_column_order == "ccw":
            a, b = cur[:, None, :], tmpl[:, idx]
        else:
            a, b = cur[:, idx], tmpl[:, None, :]
    else:
        S = c.vt_shift_match
        idx = offs[:, None] + torch.arange(tx - 2 * S)[None, :]  # (n_off, w): o + c
        a, b = cur[:, None, S : tx - S], tmpl[:, idx]
    return (a - b).abs().mean(dim=(0, 2)).tolist()


def _exhaustive(lv: LocalViewCells, view: torch.Tensor) -> tuple[int, float, float]:
    """Reference matcher: every template (a loop) at every offset (stream 0); ties: lowest template id,
    then lowest offset."""
    c = lv.config
    tx = c.template_x_size
    best = (math.inf, -1, 0)
    for t in range(int(lv.num_templates[0])):
        T = lv.templates[0, t].double()
        cur = view[0].double()
        if abs(float(T.mean() - cur.mean())) > c.vt_match_threshold + 0.005:
            continue
        for o, err in zip(lv.offsets.tolist(), _offset_errors(cur, T, lv), strict=True):
            if err < best[0] - 1e-12:
                best = (err, t, o)
    if best[0] > c.vt_match_threshold:
        return -1, best[0], 0.0
    rad = best[2] / tx * 2 * math.pi if c.vt_panoramic else 0.0
    if rad > math.pi:
        rad -= 2 * math.pi
    return best[1], best[0], rad


def test_template_is_block_mean_of_crop_scaled_to_unit():
    cfg = RatSLAMConfig(
        image_crop_x_min=2,
        image_crop_x_max=10,
        image_crop_y_min=1,
        image_crop_y_max=5,
        template_x_size=4,
        template_y_size=2,
        vt_shift_match=1,
    )
    lv = LocalViewCells(cfg, 1)
    img = torch.arange(6 * 12, dtype=torch.float64).reshape(1, 6, 12) % 251
    view = lv.preprocess(img.to(torch.uint8))
    # block (0, 0): rows 1..2, columns 2..3
    expect = float(img[0, 1:3, 2:4].mean()) / 255
    assert float(view[0, 0, 0]) == pytest.approx(expect, abs=1e-6)
    expect_last = float(img[0, 3:5, 8:10].mean()) / 255
    assert float(view[0, 1, 3]) == pytest.approx(expect_last, abs=1e-6)
    rgb = torch.stack([img, img, img], -1).to(torch.uint8)
    assert torch.allclose(lv.preprocess(rgb), view)


def test_same_image_matches_with_zero_error():
    g = torch.Generator().manual_seed(1)
    cfg = RatSLAMConfig(template_x_size=64, template_y_size=16, vt_shift_match=4, vt_step_match=1)
    lv = LocalViewCells(cfg, 1)
    a = _smooth_image(g)
    assert bool(lv.step(a[None])["new_template"])
    out = lv.step(a[None])
    assert int(out["template_id"]) == 0 and not bool(out["new_template"])
    assert float(out["vt_error"]) == 0.0


def test_different_image_makes_new_template():
    g = torch.Generator().manual_seed(2)
    cfg = RatSLAMConfig(template_x_size=64, template_y_size=16, vt_shift_match=4, vt_step_match=1)
    lv = LocalViewCells(cfg, 1)
    lv.step(_smooth_image(g)[None])
    out = lv.step(_smooth_image(g)[None])
    assert bool(out["new_template"]) and int(out["template_id"]) == 1
    assert int(lv.num_templates[0]) == 2


@pytest.mark.parametrize("order", ["ccw", "cw"])
@pytest.mark.parametrize("shift_cols", [0, 8, 37, -20, 32, 64])
def test_panoramic_circular_shift_gives_relative_angle(shift_cols, order):
    """Content moved ``s`` template columns to the right: ``current[c + s] = template[c]``. OpenRatSLAM's
    comparison (current[c] with template[c + o]) matches at ``o = -s mod 64`` and reports ``-s`` columns;
    the "cw" comparison (current[c + o] with template[c]) matches at ``o = s``. Half a turn is +pi."""
    g = torch.Generator().manual_seed(3)
    cfg = RatSLAMConfig(
        vt_panoramic=True,
        vt_panoramic_column_order=order,
        template_x_size=64,
        template_y_size=16,
        vt_step_match=1,
    )
    lv = LocalViewCells(cfg, 1, dtype=torch.float64)
    img = _smooth_image(g, 32, 256)
    lv.step(img[None])
    turned = torch.roll(img, shift_cols * 4, dims=1)  # 4 image columns per template column
    out = lv.step(turned[None])
    assert int(out["template_id"]) == 0 and float(out["vt_error"]) == 0.0
    o = (shift_cols if order == "cw" else -shift_cols) % 64
    rad = o / 64 * 2.0 * math.pi  # OpenRatSLAM's formula and order of operations
    expect = rad - 2.0 * math.pi if rad > math.pi else rad
    assert float(out["vt_rad"]) == expect  # bit-equal in float64
    sign = 1 if order == "cw" else -1
    assert expect == pytest.approx(_wrap(sign * shift_cols / 64 * 2 * math.pi), abs=1e-12)


def test_panoramic_sign_on_a_one_hot_view():
    """A single bright column at template column 1, now at column 4. OpenRatSLAM ("ccw") compares
    current[c] with template[(c + o) mod 8]: the bright columns meet at 4 + o = 1 (mod 8), o = 5, so
    vt_rad = 5/8 * 2 pi - 2 pi = -3 pi / 4; "cw" compares current[(c + o) mod 8] with template[c]: 1 + o = 4,
    o = 3, vt_rad = +3 pi / 4. Every other offset misses by 2 bright cells of 16 (error 0.25)."""
    tmpl = torch.zeros(1, 2, 8, dtype=torch.float64)
    tmpl[0, :, 1] = 1.0
    cur = torch.zeros(1, 2, 8, dtype=torch.float64)
    cur[0, :, 4] = 1.0
    for order, rad in (("ccw", 5 / 8 * 2.0 * math.pi - 2.0 * math.pi), ("cw", 3 / 8 * 2.0 * math.pi)):
        cfg = RatSLAMConfig(
            vt_panoramic=True,
            vt_panoramic_column_order=order,
            template_x_size=8,
            template_y_size=2,
            vt_step_match=1,
            vt_match_threshold=0.1,
        )
        lv = LocalViewCells(cfg, 1, dtype=torch.float64)
        lv.step_view(tmpl)
        out = lv.step_view(cur)
        assert int(out["template_id"]) == 0 and float(out["vt_error"]) == 0.0
        assert float(out["vt_rad"]) == rad
        assert rad == pytest.approx({"ccw": -0.75, "cw": 0.75}[order] * math.pi)
        shifted = cur.clone()
        shifted[0, :, 4], shifted[0, :, 3] = 0.0, 1.0  # content one column to the left (lower index)
        tid, err, r = lv.match(shifted)
        assert int(tid) == 0 and float(err) == 0.0
        # "ccw": 3 + o = 1, o = 6, -pi/2; "cw": 1 + o = 3, o = 2, +pi/2
        assert float(r) == pytest.approx({"ccw": -0.5, "cw": 0.5}[order] * math.pi, abs=1e-12)


@pytest.mark.parametrize("shift", [-4, -2, 3, 4])
def test_shifted_crop_within_shift_match_matches(shift):
    g = torch.Generator().manual_seed(4)
    cfg = RatSLAMConfig(
        template_x_size=64, template_y_size=16, vt_shift_match=4, vt_step_match=1, vt_match_threshold=0.02
    )
    lv = LocalViewCells(cfg, 1)
    wide = _smooth_image(g, 32, 160)
    lv.step(wide[None, :, 16:144])
    moved = wide[None, :, 16 + 2 * shift : 144 + 2 * shift]  # camera pans by `shift` template columns
    out = lv.step(moved)
    assert int(out["template_id"]) == 0 and float(out["vt_error"]) < 1e-6
    far = wide[None, :, 16 + 2 * 12 : 144 + 2 * 12]  # beyond vt_shift_match: no exact overlap
    assert float(lv.match(lv.preprocess(far))[1]) > 0


def test_constant_image_gives_no_nan():
    cfg = RatSLAMConfig(
        template_x_size=16,
        template_y_size=4,
        vt_shift_match=2,
        vt_step_match=1,
        vt_normalisation=0.5,
        vt_patch_normalise=2,
    )
    lv = LocalViewCells(cfg, 1)
    for value in (0, 128, 255):
        out = lv.step(torch.full((1, 16, 32), value, dtype=torch.uint8))
        assert all(torch.isfinite(v.float()).all() for k, v in out.items() if k != "vt_error")
        assert torch.isfinite(lv.templates).all()
    assert int(lv.num_templates[0]) == 1  # after patch normalisation every flat image is the same
    assert torch.allclose(lv.templates[0, 0], torch.full((4, 16), 0.5))  # flat patches map to 0.5


def test_normalisation_and_patch_normalisation_hand_worked():
    cfg = RatSLAMConfig(template_x_size=3, template_y_size=1, vt_shift_match=0, vt_normalisation=0.5)
    lv = LocalViewCells(cfg, 1)
    view = lv.preprocess(torch.tensor([[[0.1, 0.2, 0.3]]]))
    assert torch.allclose(view, torch.tensor([[[0.25, 0.5, 0.75]]]), atol=1e-6)  # mean 0.2 -> 0.5
    cfg = RatSLAMConfig(template_x_size=3, template_y_size=1, vt_shift_match=0, vt_patch_normalise=1)
    lv = LocalViewCells(cfg, 1, dtype=torch.float64)
    view = lv.preprocess(torch.tensor([[[0.0, 0.3, 0.9]]], dtype=torch.float64))
    # 3x3 windows with clamped indices: the single row repeats 3 times and the edge column once more.
    # cell 0: {0, 0, 0.3}: mu 0.1, sigma sqrt(0.02), z = -1/sqrt(2)   (in-image only would give 1/3)
    # cell 1: {0, 0.3, 0.9}: mu 0.4, sigma sqrt(0.14)
    # cell 2: {0.3, 0.9, 0.9}: mu 0.7, sigma sqrt(0.08), z = +1/sqrt(2)
    s1 = math.sqrt(0.14)
    expect = [(3 - 1 / math.sqrt(2)) / 6, ((0.3 - 0.4) / s1 + 3) / 6, (3 + 1 / math.sqrt(2)) / 6]
    assert view[0, 0].tolist() == pytest.approx(expect, abs=1e-12)


def test_patch_normalisation_clamps_window_indices_in_both_directions():
    """2 x 3 template, p = 1: the window of cell (0, 0) has row indices {0, 0, 1} and column indices
    {0, 0, 1}, so cell (0, 0) counts 4 times, (0, 1) and (1, 0) twice, (1, 1) once (of 9). With values
    a = b = c = 0, d = 0.9: mu = 0.1, sigma^2 = (8 * 0.01 + 0.64) / 9 = 0.08, z(a) = -1 / (2 sqrt 2).
    Averaging the in-image cells only would give mu = 0.225 and about 0.404 instead."""
    cfg = RatSLAMConfig(template_x_size=3, template_y_size=2, vt_shift_match=0, vt_patch_normalise=1)
    lv = LocalViewCells(cfg, 1, dtype=torch.float64)
    v = torch.tensor([[[0.0, 0.0, 0.5], [0.0, 0.9, 0.5]]], dtype=torch.float64)
    out = lv.preprocess(v)
    assert float(out[0, 0, 0]) == pytest.approx((3 - 1 / (2 * math.sqrt(2))) / 6, abs=1e-12)
    # cell (1, 2): rows {0, 1, 1}, columns {1, 2, 2}: weights (0,1):1 (0,2):2 (1,1):2 (1,2):4 ->
    # values 0 x1, 0.5 x6, 0.9 x2: mu = 4.8 / 9, z = (0.5 - mu) / sigma
    vals = [0.0] + [0.5] * 6 + [0.9] * 2
    mu = sum(vals) / 9
    sd = math.sqrt(sum((x - mu) ** 2 for x in vals) / 9)
    assert float(out[0, 1, 2]) == pytest.approx(((0.5 - mu) / sd + 3) / 6, abs=1e-12)
    # a window wider than the template (p = 3: 7 x 7 on 2 x 3) still clamps: for cell (0, 0) the row
    # indices -3..3 become 0 x4, 1 x3 and the column indices 0 x4, 1 x1, 2 x2
    big = LocalViewCells(cfg.replace(vt_patch_normalise=3), 1, dtype=torch.float64).preprocess(v)
    w = torch.tensor([[4.0], [3.0]], dtype=torch.float64) * torch.tensor([[4.0, 1.0, 2.0]])
    mu = float((w * v[0]).sum() / 49)
    sd = math.sqrt(float((w * (v[0] - mu) ** 2).sum() / 49))
    assert float(big[0, 0, 0]) == pytest.approx(((0.0 - mu) / sd + 3) / 6, abs=1e-12)


def test_patch_normalisation_flat_windows_and_min_std():
    """Flat windows (all cells equal) give 0.5, the limit of z = 0; OpenRatSLAM's result there is
    rounding noise (1/3 or 2/3) or, with an exact mean, 0/0 clipped to 1. ``sigma < min_std`` gives 0.5
    (strict, as OpenRatSLAM)."""
    cfg = RatSLAMConfig(template_x_size=5, template_y_size=1, vt_shift_match=0, vt_patch_normalise=1)
    v = torch.tensor([[[0.2, 0.2, 0.2, 0.7, 0.7]]], dtype=torch.float64)
    out = LocalViewCells(cfg, 1, dtype=torch.float64).preprocess(v)
    # windows {.2,.2,.2} {.2,.2,.2} {.2,.2,.7} {.2,.7,.7} {.7,.7,.7}; sigma of the mixed ones sqrt(1/18)
    z = (0.5 / 3) / math.sqrt(1 / 18)  # = 1/sqrt(2)
    assert out[0, 0].tolist() == pytest.approx([0.5, 0.5, (3 - z) / 6, (3 + z) / 6, 0.5], abs=1e-12)
    sigma = math.sqrt(0.5**2 * 2 / 9)  # 0.2357...
    above = LocalViewCells(cfg.replace(vt_min_patch_normalisation_std=0.24), 1, dtype=torch.float64)
    assert above.preprocess(v)[0, 0].tolist() == [0.5] * 5  # sigma < 0.24 everywhere
    below = LocalViewCells(cfg.replace(vt_min_patch_normalisation_std=0.23), 1, dtype=torch.float64)
    assert below.preprocess(v)[0, 0].tolist() == pytest.approx(out[0, 0].tolist(), abs=1e-12)
    assert 0.23 < sigma < 0.24
    # values that the summation order cannot reproduce exactly (0.1 * 9 / 9 != 0.1) are still flat
    f = LocalViewCells(cfg, 1, dtype=torch.float32).preprocess(torch.full((1, 1, 5), 0.1))
    assert f.tolist() == [[[0.5] * 5]]


def test_patch_normalisation_backends_agree():
    """The numba kernel and the tensor path: same float64 operations (summation order aside)."""
    from torchrl_ratslam.ratslam.local_view import _patch_normalise

    g = torch.Generator().manual_seed(9)
    for shape, p in (((3, 16, 64), 2), ((2, 3, 4), 2), ((1, 2, 2), 5), ((2, 10, 60), 1)):
        v = torch.rand(shape, generator=g, dtype=torch.float64)
        v[0, :, : min(3, shape[2])] = 0.3  # flat windows too
        a, b = _patch_normalise(v, p, 0.0), _patch_normalise(v, p, 0.0, numba=True)
        assert float((a - b).abs().max()) < 1e-14
        assert torch.equal(a == 0.5, b == 0.5)
        a32 = _patch_normalise(v.float(), p, 0.0)
        assert a32.dtype == torch.float32 and float((a32.double() - a).abs().max()) < 1e-7


@pytest.mark.parametrize(("panoramic", "order"), [(False, "ccw"), (True, "ccw"), (True, "cw")])
def test_pruned_matcher_equals_exhaustive_search(panoramic, order):
    g = torch.Generator().manual_seed(5)
    cfg = RatSLAMConfig(
        vt_panoramic=panoramic,
        vt_panoramic_column_order=order,
        template_x_size=32,
        template_y_size=6,
        vt_shift_match=3,
        vt_step_match=1 if panoramic else 2,
        vt_match_threshold=0.06,
    )
    lv = LocalViewCells(cfg, 1)
    base = [lv.preprocess(_smooth_image(g, 12, 64)[None]) for _ in range(40)]
    for v in base:
        lv.step_view(v)
    n_checked = n_matched = 0
    for i in range(120):
        src = base[i % 40]
        noise = (torch.rand(src.shape, generator=g) - 0.5) * (0.02 + 0.5 * (i % 5) / 4)
        q = torch.clamp(torch.roll(src, int(torch.randint(-3, 4, (1,), generator=g)), dims=2) + noise, 0, 1)
        tid, err, rad = lv.match(q)
        ref_id, ref_err, ref_rad = _exhaustive(lv, q)
        assert int(tid) == ref_id
        if ref_id >= 0:
            n_matched += 1
            assert float(err) == pytest.approx(ref_err, abs=1e-6)
            assert float(rad) == pytest.approx(ref_rad, abs=1e-6)
        else:
            assert float(err) <= ref_err + 1e-6  # a lower bound when nothing matched
        n_checked += 1
    assert 20 < n_matched < n_checked  # both outcomes exercised


def test_batched_streams_are_independent():
    g = torch.Generator().manual_seed(6)
    cfg = RatSLAMConfig(template_x_size=32, template_y_size=8, vt_shift_match=2, vt_step_match=1)
    lv = LocalViewCells(cfg, 2)
    a, b = _smooth_image(g, 16, 64), _smooth_image(g, 16, 64)
    out = lv.step(torch.stack([a, b]))
    assert out["template_id"].tolist() == [0, 0]
    out = lv.step(torch.stack([a, a]))  # stream 1 never saw `a`
    assert out["template_id"].tolist() == [0, 1] and out["new_template"].tolist() == [False, True]
    frozen = lv.step(torch.stack([b, b]), allow_create=torch.tensor([False, False]))
    assert frozen["template_id"].tolist() == [-1, 0] and not frozen["new_template"].any()
    assert lv.num_templates.tolist() == [1, 2]


def test_image_smaller_than_template_is_rejected():
    lv = LocalViewCells(RatSLAMConfig(template_x_size=64, template_y_size=16, vt_shift_match=4), 1)
    with pytest.raises(ValueError, match="smaller than the template"):
        lv.preprocess(torch.zeros(1, 8, 32, dtype=torch.uint8))


# ------------------------------------------------------------------------------------ odometry
@pytest.mark.parametrize("shift", [-7, -1, 0, 3, 12])
def test_visual_odometry_rotation_from_profile_shift(shift):
    g = torch.Generator().manual_seed(7)
    cfg = RatSLAMConfig(camera_fov_deg=90.0, camera_hz=10.0, vtrans_scaling=100.0, vtrans_max=20.0)
    vo = VisualOdometry(cfg, 1)
    wide = _smooth_image(g, 24, 200)
    vo.step(wide[None, :, 40:168])
    vtrans, vrot = vo.step(wide[None, :, 40 - shift : 168 - shift])  # content moves right by `shift`
    assert float(vrot) == pytest.approx(shift * 90.0 / 128 * 10.0 * math.pi / 180, abs=1e-6)
    assert float(vtrans) == pytest.approx(0.0, abs=1e-6)  # the shifted profile overlaps exactly


def test_visual_odometry_translation_is_scaled_profile_difference():
    cfg = RatSLAMConfig(vtrans_scaling=100.0, vtrans_max=3.0, vo_max_shift=2)
    vo = VisualOdometry(cfg, 1)
    a = torch.full((1, 4, 8), 0.5)
    vo.step(a)
    vtrans, vrot = vo.step(a + 0.01)  # uniform brightness change: profile difference 0.01 at every shift
    assert float(vtrans) == pytest.approx(1.0, abs=1e-4) and float(vrot) == 0.0
    vtrans, _ = vo.step(a + 0.2)  # 0.19 * 100 = 19 -> capped at vtrans_max
    assert float(vtrans) == pytest.approx(3.0)


def test_uint8_template_is_exact_block_mean():
    cfg = RatSLAMConfig(
        template_x_size=7, template_y_size=3, vt_shift_match=1, vt_step_match=1, image_crop_x_min=1
    )
    lv = LocalViewCells(cfg, 2)
    g = torch.Generator().manual_seed(5)
    img = torch.randint(0, 256, (2, 10, 30, 3), generator=g, dtype=torch.uint8)
    view = lv.preprocess(img)
    # crop columns 1..29 -> blocks of 29 // 7 = 4 columns (28 used), rows 10 // 3 = 3 (9 used)
    x = img[:, :9, 1:29].to(torch.float64).mean(-1) / 255.0
    expect = x.reshape(2, 3, 3, 7, 4).mean(dim=(2, 4))
    assert float((view.double() - expect).abs().max()) < 1e-7
    grey = img[..., 0]
    expect_grey = (grey[:, :9, 1:29].to(torch.float64) / 255.0).reshape(2, 3, 3, 7, 4).mean(dim=(2, 4))
    assert float((lv.preprocess(grey).double() - expect_grey).abs().max()) < 1e-7
    assert float((lv.preprocess(grey.float() / 255).double() - expect_grey).abs().max()) < 1e-6


def _column_bound_min(lv: LocalViewCells, view: torch.Tensor, s: int) -> float:
    """Reference: least column-mean lower bound over stream ``s``'s pre-filtered templates and offsets
    (what an unmatched stream reports), by loops; ``inf`` when no template passes the pre-filter."""
    c = lv.config
    cur = view[s].double()
    best = math.inf
    for t in range(int(lv.num_templates[s])):
        T = lv.templates[s, t].double()
        if abs(float(T.mean() - cur.mean())) > c.vt_match_threshold + 0.005:
            continue
        best = min(best, *_offset_errors(cur, T, lv, profile=True))
    return best


@pytest.mark.parametrize(
    ("tx", "step", "order", "patch", "dense"),
    [
        (32, 1, "ccw", 0, False),
        (30, 1, "cw", 0, False),
        (30, 1, "cw", 0, True),
        (31, 1, "ccw", 0, False),
        (64, 2, "ccw", 0, False),
        (64, 2, "cw", 0, False),
        (32, 1, "ccw", 2, True),
    ],
)
def test_panoramic_batched_matcher_equals_exhaustive_search(tx, step, order, patch, dense, monkeypatch):
    """Several streams at once (coarse block bound for tx = 32, 30, 64; none for the prime 31): exact
    revisits, rotated and noisy revisits, novel views and views no template's mean is near. ``dense``:
    the tensor path scores every pair by one cdist (as it does when most pairs are candidates, e.g.
    with patch normalised templates, whose means are all near 0.5)."""
    if dense:
        monkeypatch.setattr(local_view, "_DENSE_PAIRS", 1 << 40)
    g = torch.Generator().manual_seed(11 + tx)
    cfg = RatSLAMConfig(
        vt_panoramic=True,
        vt_panoramic_column_order=order,
        template_x_size=tx,
        template_y_size=5,
        vt_step_match=step,
        vt_match_threshold=0.05,
        vt_patch_normalise=patch,
    )
    B = 4
    lv = LocalViewCells(cfg, B)
    base = [lv.preprocess(torch.stack([_smooth_image(g, 10, 2 * tx) for _ in range(B)])) for _ in range(12)]
    for v in base:
        lv.step_view(v)
    kinds = {"matched": 0, "unmatched": 0, "no candidate": 0}
    for i in range(24):
        src = base[i % 12]
        roll = step * int(torch.randint(0, tx // step, (1,), generator=g))
        amp = (0.0, 0.03, 0.12, 0.6)[i % 4]
        noise = amp * (torch.rand(src.shape, generator=g) - 0.5)
        q = torch.clamp(torch.roll(src, roll, dims=2) + noise, 0, 1)
        if i % 6 == 5:
            q[1] = 1.0 if i % 12 == 5 else 0.0  # a flat white / black view: outside every template's mean
        tid, err, rad = lv.match(q)
        for s in range(B):
            sub = LocalViewCells(cfg, 1)
            sub.templates, sub.num_templates = lv.templates[s : s + 1], lv.num_templates[s : s + 1]
            ref_id, ref_err, ref_rad = _exhaustive(sub, q[s : s + 1])
            assert int(tid[s]) == ref_id
            if ref_id >= 0:
                kinds["matched"] += 1
                assert float(err[s]) == pytest.approx(ref_err, abs=1e-6)
                assert float(rad[s]) == pytest.approx(ref_rad, abs=1e-6)
            else:
                lb = _column_bound_min(lv, q, s)
                kinds["unmatched" if math.isfinite(lb) else "no candidate"] += 1
                if math.isfinite(lb):
                    assert float(err[s]) == pytest.approx(lb, abs=1e-6)
                else:
                    assert math.isinf(float(err[s]))
                assert float(rad[s]) == 0.0
    assert all(n > 0 for n in kinds.values()), kinds


def test_state_dict_keys_and_load_checks_name_the_key():
    """The saved local-view state is ``templates`` (trimmed to the largest count), ``num_templates`` and
    ``current_id``; a reload rebuilds the derived means and lower-bound bank, so matching continues
    exactly; bad states are refused naming the key, and a refused load changes nothing."""
    g = torch.Generator().manual_seed(21)
    for panoramic in (False, True):
        cfg = RatSLAMConfig(
            template_x_size=32, template_y_size=6, vt_shift_match=3, vt_step_match=1, vt_panoramic=panoramic
        )
        lv = LocalViewCells(cfg, 2, capacity=2)
        views = [lv.preprocess(torch.stack([_smooth_image(g, 12, 64) for _ in range(2)])) for _ in range(5)]
        for v in views:
            lv.step_view(v, allow_create=torch.tensor([True, False]) if v is views[2] else None)
        sd = lv.state_dict()
        assert list(sd) == ["templates", "num_templates", "current_id"]
        assert sd["templates"].shape == (2, 5, 6, 32) and sd["templates"].dtype == torch.float32
        assert sd["num_templates"].tolist() == [5, 4] and sd["num_templates"].dtype == torch.int64
        other = LocalViewCells(cfg, 2)
        other.load_state_dict(sd)
        assert torch.allclose(other.means[:, :5], lv.means[:, :5], rtol=1e-6, atol=0)
        assert torch.allclose(other.profiles[:, :5], lv.profiles[:, :5], rtol=1e-6, atol=0)
        for v in views:
            for a, b in zip(lv.match(v), other.match(v), strict=True):
                assert torch.equal(a, b)
        before = {k: v.clone() for k, v in other.state_dict().items()}
        bad_states = {
            "templates": {**sd, "templates": sd["templates"].double()},
            "num_templates": {**sd, "num_templates": torch.tensor([6, 0])},
            "current_id": {**sd, "current_id": torch.tensor([5, 0])},
        }
        for key, bad in bad_states.items():
            with pytest.raises(ValueError, match=f"LocalViewCells.load_state_dict: '{key}'"):
                other.load_state_dict(bad)
        with pytest.raises(ValueError, match="missing key 'current_id'"):
            other.load_state_dict({k: v for k, v in sd.items() if k != "current_id"})
        assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())


def test_visual_odometry_state_before_and_after_the_first_frame():
    cfg = RatSLAMConfig.from_preset("virtual_tour")
    vo = VisualOdometry(cfg, batch_size=2)
    empty = vo.state_dict()
    shapes = {k: tuple(v.shape) for k, v in empty.items()}
    assert shapes == {"prev_trans": (2, 0), "prev_rot": (2, 0), "has_prev": (2,)}
    g = torch.Generator().manual_seed(22)
    imgs = [torch.stack([_smooth_image(g, 64, 256) for _ in range(2)]) for _ in range(3)]
    vo.step(imgs[0])
    sd = vo.state_dict()
    assert sd["prev_trans"].shape[0] == 2 and sd["prev_trans"].shape[1] > 0 and sd["has_prev"].all()
    fresh, again = VisualOdometry(cfg, batch_size=2), VisualOdometry(cfg, batch_size=2)
    fresh.load_state_dict(sd)
    again.load_state_dict(empty)
    assert again.step(imgs[1])[0].tolist() == [0.0, 0.0]  # no previous frame yet
    for a, b in zip(vo.step(imgs[1]), fresh.step(imgs[1]), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="'has_prev' has shape"):
        fresh.load_state_dict({**sd, "has_prev": torch.ones(3, dtype=torch.bool)})
    with pytest.raises(ValueError, match="missing key 'prev_rot'"):
        fresh.load_state_dict({k: v for k, v in sd.items() if k != "prev_rot"})
