"""FlowMatchNet: the API contract, bad input, numerics of the fast paths, and a quality bound."""

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
skimage_data = pytest.importorskip("skimage.data")

import flowverify.match.flowmatchnet as fm  # noqa: E402
import flowverify.match.windows as windows  # noqa: E402
from flowverify import FlowMatchNet  # noqa: E402
from flowverify.errors import InputError  # noqa: E402


@pytest.fixture(scope="module")
def net():
    return FlowMatchNet.from_pretrained("flowmatchnet-s1", threads=2)  # the tests were set on s1


def _pair(angle=12.0, scale=0.85, seed=0):
    """A real photo (astronaut) as template, and its warp by a known homography on a gravel background."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(skimage_data.astronaut(), (256, 256), interpolation=cv2.INTER_AREA)
    mask = np.zeros((256, 256), np.uint8)
    cv2.ellipse(mask, (128, 120), (95, 110), 0, 0, 360, 1, -1)
    a = cv2.getRotationMatrix2D((128, 128), angle, scale)
    h = np.vstack([a, [0, 0, 1]])
    h[2, :2] = rng.normal(0, 2e-4, 2)
    bg = cv2.resize(np.repeat(skimage_data.gravel()[..., None], 3, 2), (256, 256))
    warped = cv2.warpPerspective(img, h, (256, 256))
    alpha = cv2.warpPerspective(mask.astype(np.float32), h, (256, 256))[..., None]
    crop = (alpha * warped + (1 - alpha) * bg).astype(np.uint8)
    return img, mask, crop, h


def _gt(h, template_xy):
    p = cv2.perspectiveTransform(
        (template_xy - 0.5).reshape(-1, 1, 2).astype(np.float64), h
    ).reshape(-1, 2)
    return p + 0.5


def test_match_contract(net):
    img, mask, crop, _ = _pair()
    m = net.match(img, mask, crop)
    n = int(mask.sum())
    assert (
        m.template_xy.shape == (n, 2) and m.crop_xy.shape == (n, 2) and m.confidence.shape == (n,)
    )
    assert np.isfinite(m.crop_xy).all() and ((m.confidence >= 0) & (m.confidence <= 1)).all()
    assert m.template_xy.dtype == np.float32 and m.stride == 4


def test_learned_flow_beats_identity_and_is_accurate(net):
    # an integration bound on real behaviour, not a stored number
    img, mask, crop, h = _pair()
    m = net.match(img, mask, crop)
    err = np.linalg.norm(m.crop_xy - _gt(h, m.template_xy), axis=1)
    identity = np.linalg.norm(m.template_xy - _gt(h, m.template_xy), axis=1)
    assert np.median(err) < 0.5 * np.median(identity)
    assert (err < 5).mean() > 0.3


@pytest.mark.parametrize("name", ["flowmatchnet-s2", "flowmatchnet-s2c"])
def test_every_shipped_weights_file_loads_and_matches(name):
    # stage-2 weights (s2c with context blocks, its config read from the file) on real photos
    net = FlowMatchNet.from_pretrained(name, threads=2)
    assert net.module.config.context == (name == "flowmatchnet-s2c")
    img, mask, crop, h = _pair()
    m = net.match(img, mask, crop)
    err = np.linalg.norm(m.crop_xy - _gt(h, m.template_xy), axis=1)
    assert (err < 5).mean() > 0.5 and np.isfinite(m.confidence).all()


def test_batched_equals_single_and_non_square_crop(net):
    img, mask, crop, _ = _pair()
    img2, mask2, _, _ = _pair(angle=-20, seed=1)
    mask2 = mask2.copy()
    mask2[: mask2.shape[0] // 3] = 0  # a smaller mask: fewer points than the first template
    crop = cv2.resize(crop, (200, 150))
    single = [net.match(img, mask, crop), net.match(img2, mask2, crop)]
    batch = net.match_prepared(
        [net.prepare_template(img, mask), net.prepare_template(img2, mask2)], crop
    )
    assert len(batch[0]) != len(batch[1])  # masks of other sizes: padded in the batched lookups
    for a, b in zip(single, batch, strict=True):
        assert np.allclose(a.crop_xy, b.crop_xy, atol=1e-3)
        assert np.allclose(a.confidence, b.confidence, atol=1e-4)
        assert np.allclose(a.head.features, b.head.features, atol=1e-4)
    assert (
        single[0].crop_xy[:, 0].max() < 260 and single[0].crop_xy[:, 1].max() < 200
    )  # crop pixels


def test_refine_top_k(net):
    img, mask, crop, _ = _pair()
    templates = [net.prepare_template(img, mask)] + [
        net.prepare_template(np.full_like(img, 90), mask) for _ in range(3)
    ]
    out = net.match_prepared(templates, crop, refine_top_k=1)
    assert sorted(m.stride for m in out) == [4, 16, 16, 16]
    assert out[0].stride == 4  # the true viewpoint has the highest coarse confidence


@pytest.mark.parametrize(
    ("template", "mask", "crop", "message"),
    [
        (
            np.zeros((64, 64, 3), np.uint8),
            np.zeros((64, 64), np.uint8),
            np.zeros((64, 64, 3), np.uint8),
            "mask is empty",
        ),
        (
            np.zeros((64, 64, 3), np.uint8),
            np.ones((32, 64), np.uint8),
            np.zeros((64, 64, 3), np.uint8),
            "must match",
        ),
        (
            np.zeros((64, 64, 3), np.uint8),
            np.ones((64, 64), np.uint8),
            np.zeros((4, 40, 3), np.uint8),
            "at least 8",
        ),
        (np.zeros((64, 64, 3), np.uint8), None, np.zeros((64, 64, 3), np.uint8), "no mask"),
        (
            np.zeros((64, 64, 2), np.uint8),
            np.ones((64, 64), np.uint8),
            np.zeros((64, 64, 3), np.uint8),
            "H x W x 3",
        ),
    ],
)
def test_bad_input(net, template, mask, crop, message):
    with pytest.raises(InputError, match=message):
        net.match(template, mask, crop)


def test_gray_and_rgba_inputs(net):
    img, mask, crop, _ = _pair()
    rgba = np.dstack([img, mask * 255])
    a = net.match(rgba, None, crop)  # mask from alpha
    b = net.match(
        cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), mask, cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
    )
    assert len(a.template_xy) == len(b.template_xy) == int(mask.sum())


def test_lookup_correlation_equals_sampling(net):
    # the all-pairs lookup used on small grids gives the numbers of per-channel sampling
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(2, 3, 256, 256)).astype(np.float32))
    module = net.module
    with torch.inference_mode():
        ft, fc = module.encode(x), module.encode(x.flip(0))
        mask = torch.ones(2, 1, 256, 256)
        fast = module.forward_features(ft, fc, mask, full_resolution=False)["levels"]
        old = fm.LOOKUP_MAX_CELLS
        try:
            fm.LOOKUP_MAX_CELLS = 0
            slow = module.forward_features(ft, fc, mask, full_resolution=False)["levels"]
        finally:
            fm.LOOKUP_MAX_CELLS = old
    for (_, a, _), (_, b, _) in zip(fast, slow, strict=True):
        assert torch.allclose(a, b, atol=1e-3)


@pytest.mark.parametrize("radius", [2, 3])
def test_window_correlation_equals_sampling_every_channel(radius):
    # both gathers (from the crop's cell runs, from the all-pairs product) give each channel
    # bilinearly sampled at the window's points (zero padding), dotted with the template cell:
    # inside, across the border, wholly outside, NaN
    from torch.nn import functional as F

    g = torch.Generator().manual_seed(radius)
    t = F.normalize(torch.randn(3, 16, 64, 64, generator=g), dim=1)
    c = F.normalize(torch.randn(1, 16, 64, 64, generator=g), dim=1)
    xy = torch.rand(3, 2, 64, 64, generator=g) * 400 - 72  # some windows past every edge
    xy[0, :, :4] = -1e6
    xy[1, 0, :4] = 1e6
    xy[2, :, :2, :2] = float("nan")
    stride = fm.SIZE // 64
    d = torch.arange(-radius, radius + 1, dtype=torch.float32) * stride
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    off = torch.stack([dx.reshape(-1), dy.reshape(-1)], -1)
    pts = xy.permute(0, 2, 3, 1).unsqueeze(1) + off.view(1, -1, 1, 1, 2)
    k = off.shape[0]
    grid = torch.nan_to_num(pts / fm.SIZE * 2 - 1, nan=-10.0).reshape(3, k * 64, 64, 2)
    sampled = F.grid_sample(c.expand(3, -1, -1, -1), grid, align_corners=False)
    want = (sampled.view(3, 16, k, 64, 64) * t.unsqueeze(2)).sum(1)
    for got in (
        windows.window_correlation(t, windows.window_rows(c, radius), xy, radius, fm.SIZE),
        windows.lookup_correlation(t, c, xy, radius, fm.SIZE),
    ):
        assert got.shape == want.shape
        assert torch.allclose(got, want, atol=1e-5)
        assert (got[0, :, :4] == 0).all() and (got[2, :, :2, :2] == 0).all()
    # a batch of crops, one per template
    cs = torch.cat([c, c.flip(3), c.flip(2)])
    sampled = F.grid_sample(cs, grid, align_corners=False)
    want = (sampled.view(3, 16, k, 64, 64) * t.unsqueeze(2)).sum(1)
    for got in (
        windows.window_correlation(t, windows.window_rows(cs, radius), xy, radius, fm.SIZE),
        windows.lookup_correlation(t, cs, xy, radius, fm.SIZE),
    ):
        assert torch.allclose(got, want, atol=1e-5)


def test_a_crop_matched_again_reuses_its_encoding_and_gives_the_same_matches():
    # FRival matches the rivals' templates on the crop just matched: its encoder features are
    # reused, and the matches are those a fresh network gives; other pixels are encoded anew
    img, mask, crop, _ = _pair()
    img2, mask2, crop2, _ = _pair(angle=-20, seed=1)
    cached = FlowMatchNet.from_pretrained("flowmatchnet-s1", threads=2)
    t1, t2 = cached.prepare_template(img, mask), cached.prepare_template(img2, mask2)
    cached.match_prepared([t1], crop, refine_top_k=1)
    again = cached.match_prepared([t2, t1], crop.copy(), refine_top_k=1)  # equal pixels
    fresh = FlowMatchNet.from_pretrained("flowmatchnet-s1", threads=2)
    want = fresh.match_prepared([t2, t1], crop, refine_top_k=1)
    for a, b in zip(again, want, strict=True):
        assert np.array_equal(a.crop_xy, b.crop_xy) and np.array_equal(a.confidence, b.confidence)
    first = cached._last_crop[1]
    changed = crop.copy()
    changed[100:120, 100:120] = 0  # the same array object reused with other pixels
    cached.match_prepared([t1], changed)
    assert cached._last_crop[1] is not first
    other = cached.match_prepared([t1], crop2)
    assert np.array_equal(other[0].crop_xy, fresh.match_prepared([t1], crop2)[0].crop_xy)


def _whole_coarse(module, t16, c16, mask):
    """The coarse level as the architecture defines it (one decoder over the concatenated
    input, the correlation projected as an image, the temperature after the product)."""
    from torch.nn import functional as F

    b, _, h, w = t16.shape
    t = F.normalize(module.proj16(fm.coord_channels(t16)), dim=1).flatten(2)
    c = F.normalize(module.proj16(fm.coord_channels(c16)), dim=1).flatten(2)
    corr = torch.bmm(t.transpose(1, 2), c) * module.temperature
    centres = fm.coord_grid(1, h, w, fm.SIZE / h).flatten(2)[0].t()
    soft = (corr.softmax(-1) @ centres).transpose(1, 2).reshape(b, 2, h, w)
    m16 = F.adaptive_avg_pool2d(mask, (h, w))
    x = [
        module.corr_proj(corr.transpose(1, 2).reshape(b, h * w, h, w)),
        t.view(b, -1, h, w),
        soft / fm.SIZE * 2 - 1,
        fm.coord_channels(m16)[:, 1:],
        m16,
    ]
    z = module.dec16(torch.cat(x, 1))
    out = module.head16(z)
    return soft + out[:, :2] * 16, out[:, 2:3], z


def test_template_and_crop_sides_give_the_whole_network(net):
    # what is computed once per template (TemplateSide) and once per crop (CropSide) gives what
    # the decoders compute on the concatenated input of each pair, up to float rounding
    from torch.nn import functional as F

    module = net.module
    x = torch.from_numpy(np.random.default_rng(1).normal(size=(3, 3, 256, 256)).astype(np.float32))
    mask = (torch.rand(3, 1, 256, 256, generator=torch.Generator().manual_seed(0)) > 0.4).float()
    with torch.inference_mode():
        ft, fc = module.encode(x), module.encode(x[:1].flip(3))
        ts, cs = module.template_side(ft, mask), module.crop_side(fc)  # one crop, 3 templates
        xy, conf, z = module.coarse(ts, cs)
        want = _whole_coarse(module, ft[2], fc[2].expand(3, -1, -1, -1), mask)
        for got, ref in zip((xy, conf, z), want, strict=True):
            assert torch.allclose(got, ref, atol=1e-3, rtol=1e-4)
        # the stride-8 level: its decoder over [window correlation, t, xy, mask, hidden]
        ref8 = module.ref8
        xy8 = F.interpolate(xy, scale_factor=2, mode="bilinear", align_corners=False)
        got = ref8(ts.t8, ts.pre8, cs.c8, xy8, z, 8)
        t8 = F.normalize(ref8.proj(fm.coord_channels(ft[1])), dim=1)
        c8 = F.normalize(ref8.proj(fm.coord_channels(fc[1])), dim=1)
        k = (2 * ref8.radius + 1) ** 2
        d = torch.arange(-ref8.radius, ref8.radius + 1, dtype=torch.float32) * 8
        dy, dx = torch.meshgrid(d, d, indexing="ij")
        off = torch.stack([dx.reshape(-1), dy.reshape(-1)], -1)
        grid = (xy8.permute(0, 2, 3, 1).unsqueeze(1) + off.view(1, -1, 1, 1, 2)) / fm.SIZE * 2 - 1
        sampled = F.grid_sample(
            c8.expand(3, -1, -1, -1), grid.reshape(3, k * 32, 32, 2), align_corners=False
        )
        corr = (sampled.view(3, -1, k, 32, 32) * t8.unsqueeze(2)).sum(1)
        hidden = ref8.squeeze(F.interpolate(z, size=(32, 32), mode="bilinear", align_corners=False))
        m8 = F.adaptive_avg_pool2d(mask, (32, 32))
        zz = ref8.decoder(torch.cat([corr, t8, xy8 / fm.SIZE * 2 - 1, m8, hidden], 1))
        out = ref8.head(ref8.context(zz))
        assert torch.allclose(got[0], xy8 + out[:, :2] * 8, atol=1e-2, rtol=1e-4)
        assert torch.allclose(got[1], out[:, 2:3], atol=1e-3)


def test_head_only_matches_are_the_full_matches_at_the_head_points():
    from flowverify.match.api import FlowMatcher

    img, mask, crop, _ = _pair()
    img2, mask2, _, _ = _pair(angle=-20, seed=1)
    matcher = FlowMatcher(FlowMatchNet.from_pretrained("flowmatchnet-s2c", threads=2), 1)
    prepared = [matcher.prepare(img, mask > 0), matcher.prepare(img2, mask2 > 0)]
    full, head = matcher.match(prepared, crop), matcher.match(prepared, crop, head_only=True)
    for a, b, p in zip(full, head, prepared, strict=True):
        s = p.net.sample
        assert len(b) == len(s) < len(a) and a.stride == b.stride
        assert np.array_equal(a.template_xy[s], b.template_xy)
        # the same arithmetic on other shapes: some CPUs' kernels round the last bit differently
        close = dict(rtol=1e-6, atol=1e-7)
        assert np.allclose(a.crop_xy[s], b.crop_xy, **close)
        assert np.allclose(a.confidence[s], b.confidence, **close)
        for key in ("features", "inputs", "same"):
            assert np.allclose(getattr(a.head, key), getattr(b.head, key), **close)


def test_head_only_passes_refine_their_own_number_of_viewpoints():
    # rival_refine_top_k: the rivals' (head-only) passes refine k viewpoints, 0 none; the
    # detection's own pass keeps refine_top_k
    from flowverify.match.api import FlowMatcher

    img, mask, crop, _ = _pair()
    img2, mask2, _, _ = _pair(angle=-20, seed=1)
    net = FlowMatchNet.from_pretrained("flowmatchnet-s2c", threads=2)
    same, coarse = FlowMatcher(net, 1), FlowMatcher(net, 1, rival_refine_top_k=0)
    prepared = [same.prepare(img, mask > 0), same.prepare(img2, mask2 > 0)]
    assert sorted(m.stride for m in same.match(prepared, crop, True, rival=True)) == [4, 16]
    assert [m.stride for m in coarse.match(prepared, crop, True, rival=True)] == [16, 16]
    # the object's own pass keeps refine_top_k, on every point or the head's only
    assert sorted(m.stride for m in coarse.match(prepared, crop, head_only=True)) == [4, 16]
    own = [m.stride for m in coarse.match(prepared, crop)]
    assert own == [m.stride for m in same.match(prepared, crop)] and sorted(own) == [4, 16]


def test_a_pass_that_refines_fewer_gives_the_coarse_level_beside_the_refined_one():
    # the rivals' passes refine none: the object's refined viewpoints carry their coarse level
    # (the head's points), the numbers the rivals' coarse passes give for the same templates
    from flowverify.match.api import FlowMatcher

    img, mask, crop, _ = _pair()
    img2, mask2, _, _ = _pair(angle=-20, seed=1)
    net = FlowMatchNet.from_pretrained("flowmatchnet-s2c", threads=2)
    fair, plain = FlowMatcher(net, 1, rival_refine_top_k=0), FlowMatcher(net, 1)
    assert fair.coarse_levels and not plain.coarse_levels
    assert not FlowMatcher(net, 3, rival_refine_top_k=3).coarse_levels
    prepared = [fair.prepare(img, mask > 0), fair.prepare(img2, mask2 > 0)]
    own = fair.match(prepared, crop)
    assert all(m.coarse is None for m in plain.match(prepared, crop))
    rivals = fair.match(prepared, crop, True, rival=True)  # every viewpoint at stride 16
    refined = [i for i, m in enumerate(own) if m.stride == 4]
    assert len(refined) == 1 and own[1 - refined[0]].coarse is None
    i = refined[0]
    c, r = own[i].coarse, rivals[i]
    assert c.stride == 16 == r.stride and c.coarse is None
    close = dict(rtol=1e-5, atol=1e-6)
    assert np.allclose(c.crop_xy, r.crop_xy, **close)
    assert np.allclose(c.head.same, r.head.same, **close)
    assert not np.allclose(c.head.same, own[i].head.same[: len(c.head.same)])


def test_a_head_pass_can_match_only_the_viewpoints_most_like_the_crop():
    from flowverify.match.api import FlowMatcher

    img, mask, crop, _ = _pair()
    other = cv2.resize(skimage_data.coffee(), (256, 256), interpolation=cv2.INTER_AREA)
    flipped = np.ascontiguousarray(img[::-1])
    net = FlowMatchNet.from_pretrained("flowmatchnet-s2c", threads=2)
    top1 = FlowMatcher(net, 1, rival_refine_top_k=0, rival_top_k=1)
    prepared = [top1.prepare(t, mask > 0) for t in (other, img, flipped)]
    # the crop is a warp of the second template: it is the one most like it
    assert net.most_like([p.net for p in prepared], crop, 1) == [1]
    assert net.most_like([p.net for p in prepared], crop, 2)[0] <= 1
    assert net.most_like([p.net for p in prepared], crop, 9) == [0, 1, 2]
    kept = top1.match(prepared, crop, True, rival=True)
    alone = FlowMatcher(net, 1, rival_refine_top_k=0).match(prepared[1:2], crop, True, rival=True)
    assert len(kept) == 1 and np.allclose(kept[0].head.same, alone[0].head.same, atol=1e-6)
    # the object's own pass matches every viewpoint, whatever rival_top_k says
    assert len(top1.match(prepared, crop)) == len(top1.match(prepared, crop, True)) == 3
