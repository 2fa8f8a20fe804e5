"""Local view cells: template extraction, matching semantics, pruning exactness; visual odometry."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_ratslam.ratslam import LocalViewCells, RatSLAMConfig, VisualOdometry

pytestmark = pytest.mark.usefixtures("backend")  # numba kernels and tensor path alike


def _smooth_image(g: torch.Generator, h: int = 32, w: int = 128) -> torch.Tensor:
    """Random image with structure at several scales (uint8)."""
    coarse = torch.rand(1, 1, 4, 16, generator=g)
    img = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)[0, 0]
    img = 0.7 * img + 0.3 * torch.rand(h, w, generator=g)
    return (img * 255).to(torch.uint8)


def _exhaustive(lv: LocalViewCells, view: torch.Tensor) -> tuple[int, float, float]:
    """Reference matcher: loops over every template and offset (stream 0)."""
    c = lv.config
    tx = c.template_x_size
    best = (math.inf, -1, 0)
    for t in range(int(lv.num_templates[0])):
        T = lv.templates[0, t].double()
        cur = view[0].double()
        if abs(float(T.mean() - cur.mean())) > c.vt_match_threshold + 0.005:
            continue
        for o in lv.offsets.tolist():
            if c.vt_panoramic:
                err = float((torch.roll(cur, -o, dims=1) - T).abs().mean())
            else:
                S = c.vt_shift_match
                err = float((cur[:, S : tx - S] - T[:, o : o + tx - 2 * S]).abs().mean())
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


@pytest.mark.parametrize("shift_cols", [0, 8, 37, -20, 64])
def test_panoramic_circular_shift_gives_relative_angle(shift_cols):
    g = torch.Generator().manual_seed(3)
    cfg = RatSLAMConfig(vt_panoramic=True, template_x_size=64, template_y_size=16, vt_step_match=1)
    lv = LocalViewCells(cfg, 1)
    img = _smooth_image(g, 32, 256)
    lv.step(img[None])
    turned = torch.roll(img, shift_cols * 4, dims=1)  # 4 image columns per template column
    out = lv.step(turned[None])
    assert int(out["template_id"]) == 0
    expect = math.remainder(shift_cols / 64 * 2 * math.pi, 2 * math.pi)
    step = 2 * math.pi / 64
    diff = abs(math.remainder(float(out["vt_rad"]) - expect, 2 * math.pi))
    assert diff <= step + 1e-6
    assert -math.pi < float(out["vt_rad"]) <= math.pi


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
    lv = LocalViewCells(cfg, 1)
    view = lv.preprocess(torch.tensor([[[0.0, 0.3, 0.9]]]))
    # pixel 0: window {0, 0.3}: mu 0.15, sigma 0.15 -> ((0-0.15)/0.15+3)/6 = 1/3
    # pixel 1: window {0, .3, .9}: mu 0.4, sigma sqrt(0.14) -> ((0.3-0.4)/0.37417+3)/6
    s1 = math.sqrt(((0 - 0.4) ** 2 + (0.3 - 0.4) ** 2 + (0.9 - 0.4) ** 2) / 3)
    expect = [1 / 3, ((0.3 - 0.4) / s1 + 3) / 6, ((0.9 - 0.6) / 0.3 + 3) / 6]
    assert view[0, 0].tolist() == pytest.approx(expect, abs=1e-5)


@pytest.mark.parametrize("panoramic", [False, True])
def test_pruned_matcher_equals_exhaustive_search(panoramic):
    g = torch.Generator().manual_seed(5)
    cfg = RatSLAMConfig(
        vt_panoramic=panoramic,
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
        for o in lv.offsets.tolist():
            shifted = torch.roll(cur, -o, dims=1)
            best = min(best, float((shifted.mean(0) - T.mean(0)).abs().mean()))
    return best


@pytest.mark.parametrize(("tx", "step"), [(32, 1), (30, 1), (31, 1), (64, 2)])
def test_panoramic_batched_matcher_equals_exhaustive_search(tx, step):
    """Several streams at once (coarse block bound for tx = 32, 30, 64; none for the prime 31): exact
    revisits, rotated and noisy revisits, novel views and views no template's mean is near."""
    g = torch.Generator().manual_seed(11 + tx)
    cfg = RatSLAMConfig(
        vt_panoramic=True, template_x_size=tx, template_y_size=5, vt_step_match=step, vt_match_threshold=0.05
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
