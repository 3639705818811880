"""GIM: configuration presets, encoders, the semi-dense matcher's pieces, top-k selection,
the fusion of eq. 4, the supervision helpers (mambavo.nets.{config,encoders,matcher,gim,
losses})."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as Fn

from mambavo.nets import (PRESETS, FeatureFusion, Matches, get_config, make_gim,
                          select_spread)
from mambavo.nets.common import FeatureMap, masked_attention, sample_bilinear
from mambavo.nets.config import ContextConfig, GMMConfig, MatcherConfig, NetConfig
from mambavo.nets.encoders import ContextEncoder
from mambavo.nets.losses import (build_targets, coarse_loss, correspondence_at, match_errors,
                                 matcher_loss)
from mambavo.nets.matcher import SemiDenseMatcher, mutual_nearest


# The small networks are timed and compared on one thread (results do not depend on it).
pytestmark = pytest.mark.usefixtures("one_torch_thread")


TINY = NetConfig(
    name="tiny",
    context=ContextConfig(dim=16, patch=8, depth=1, heads=2),
    matcher=MatcherConfig(dims=(16, 24, 32), blocks=(1, 1, 1), heads=2, layers=1, agg=2,
                          threshold=0.0),
    gmm=GMMConfig(dim=16, heads=2, blocks=1, d_state=4),
    k=16, image_size=(48, 64))


def images(b=1, h=48, w=64, seed=0, channels=3):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, channels, h, w, generator=g)


def shifted_pair(b=1, h=48, w=64, dx=3, dy=2, seed=0):
    """A smooth random image and its copy shifted by (dx, dy), with the exact dense
    correspondences (pixel (u, v) of image0 is at (u + dx, v + dy) in image1)."""
    g = torch.Generator().manual_seed(seed)
    big = Fn.interpolate(torch.rand(b, 3, h // 4 + 8, w // 4 + 8, generator=g),
                         size=(h + 32, w + 32), mode="bilinear", align_corners=False)
    img0 = big[..., 16:16 + h, 16:16 + w]
    img1 = big[..., 16 - dy:16 - dy + h, 16 - dx:16 - dx + w]
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                          torch.arange(w, dtype=torch.float32), indexing="ij")
    coords = torch.stack([u + dx, v + dy], -1).expand(b, h, w, 2).clone()
    valid = (coords[..., 0] <= w - 1) & (coords[..., 1] <= h - 1)
    return img0, img1, coords, valid


# --- configuration -------------------------------------------------------------------------
def test_presets():
    assert set(PRESETS) == {"paper", "default"}
    paper = get_config("paper")
    assert paper.token_dim == 384 and paper.context.dim == 384 and paper.context.patch == 14
    assert paper.context.depth == 12 and paper.matcher.dims == (64, 128, 256)
    assert paper.gmm.window == 10 and paper.matcher.layers == 4
    d = get_config("default", k=32)
    assert d.k == 32 and d.token_dim == 64
    assert d.to_dict()["gmm"]["dim"] == 64
    with pytest.raises(ValueError):
        get_config("huge")
    with pytest.raises(ValueError):
        MatcherConfig(dims=(16, 24, 30), heads=4)
    with pytest.raises(ValueError):
        NetConfig(image_size=(100, 64))


# --- shared pieces ---------------------------------------------------------------------------
@pytest.mark.parametrize("stride", [1.0, 2.0, 8.0, 14.0])
def test_feature_map_sampling_equals_grid_sample(stride):
    g = torch.Generator().manual_seed(1)
    data = torch.randn(2, 5, 6, 7, generator=g, dtype=torch.float64)
    h_img, w_img = 6 * stride, 7 * stride
    pts = torch.rand(2, 11, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [w_img + 4, h_img + 4], dtype=torch.float64) - 2
    ours = FeatureMap(data, stride).sample(pts)
    grid = torch.stack([2 * (pts[..., 0] + 0.5) / (stride * 7) - 1,
                        2 * (pts[..., 1] + 0.5) / (stride * 6) - 1], -1)[:, None]
    ref = Fn.grid_sample(data, grid, mode="bilinear", padding_mode="border",
                         align_corners=False)[:, :, 0].transpose(1, 2)
    assert (ours - ref).abs().max().item() <= 1e-12


def test_integer_pixels_of_a_half_map_are_its_x2_upsampling():
    data = torch.randn(1, 3, 5, 6, dtype=torch.float64)
    up = Fn.interpolate(data, scale_factor=2.0, mode="bilinear", align_corners=False)
    v, u = torch.meshgrid(torch.arange(10), torch.arange(12), indexing="ij")
    pts = torch.stack([u, v], -1).reshape(1, -1, 2).double()
    s = sample_bilinear(data, torch.zeros(1, 120, dtype=torch.long), pts, 2.0)
    assert (s[0].T.reshape(3, 10, 12) - up[0]).abs().max().item() <= 1e-12


def test_masked_attention_ignores_masked_keys():
    q, k, v = torch.randn(2, 3, 4), torch.randn(2, 5, 4), torch.randn(2, 5, 4)
    mask = torch.tensor([[1, 1, 0, 1, 0], [0, 0, 0, 0, 0]], dtype=torch.bool)
    out = masked_attention(q, k, v, mask)
    k2, v2 = k.clone(), v.clone()
    k2[0, ~mask[0]] = 1e4
    v2[0, ~mask[0]] = -1e4
    out2 = masked_attention(q, k2, v2, mask)
    assert torch.allclose(out[0], out2[0], atol=1e-6)
    assert torch.isfinite(out[1]).all()  # no valid key at all: finite, callers mask it


# --- encoders ----------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["default", "paper"])
def test_context_encoder_shapes(preset):
    cfg = get_config(preset).context
    enc = ContextEncoder(cfg)
    with torch.no_grad():
        fm = enc(images(2, 48, 64))
    p = cfg.patch
    assert fm.data.shape == (2, cfg.dim, -(-48 // p), -(-64 // p)) and fm.stride == p
    c = fm.sample(torch.tensor([[[0.0, 0.0], [63.0, 47.0], [10.3, 20.7]]]).expand(2, 3, 2))
    assert c.shape == (2, 3, cfg.dim)
    with pytest.raises(ValueError):
        enc(torch.rand(1, 2, 48, 64))


# --- matcher -----------------------------------------------------------------------------------
def test_mutual_nearest_and_threshold():
    conf = torch.zeros(1, 4, 4)
    conf[0, 0, 1] = 0.9
    conf[0, 1, 1] = 0.5   # column 1's max is row 0: not mutual
    conf[0, 2, 3] = 0.15  # below the threshold
    conf[0, 3, 0] = 0.4
    b, i, j = mutual_nearest(conf, 0.2, 0, (2, 2), (2, 2))
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (3, 0)]
    b, i, j = mutual_nearest(conf, 0.2, 1, (2, 2), (2, 2))  # 2x2 grids: all on the border
    assert i.numel() == 0


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_gim_shapes_for_every_preset(preset):
    cfg = replace(get_config(preset), k=12)
    gim = make_gim(cfg)
    matcher_cfg = replace(cfg.matcher, threshold=0.0)  # untrained: keep every mutual match
    gim.matcher.cfg = matcher_cfg
    x0, x1 = images(2, 64, 96, 0), images(2, 64, 96, 1)
    with torch.no_grad():
        out = gim(x0, x1)
    k, d = 12, cfg.token_dim
    assert out.matches.p_r.shape == out.matches.p_t.shape == (2, k, 2)
    assert out.matches.conf.shape == out.matches.mask.shape == (2, k)
    assert out.G.shape == (2, k, cfg.matcher.fine_dim)
    assert out.C.shape == (2, k, cfg.context.dim)
    assert out.F.shape == (2, k, d) and (out.F >= 0).all()
    assert out.features.fine_t.data.shape == (2, cfg.matcher.fine_dim, 32, 48)
    assert out.feats_t.coarse.shape == (2, cfg.matcher.coarse_dim, 8, 12)
    m = out.matches.mask
    assert m.any()
    assert out.F[~m].abs().sum().item() == 0.0
    # tokens at arbitrary pixels (another front end) from the same maps
    G, C, F = gim.tokens_at(out.features, out.matches.p_t, m)
    assert torch.allclose(F, out.F, atol=1e-6)
    pts = torch.rand(2, 7, 2) * torch.tensor([95.0, 63.0])
    G2, C2, F2 = gim.tokens_at(gim.pair_features(x0, x1), pts)
    assert F2.shape == (2, 7, d)


def test_matches_are_semi_dense_and_refined_inside_their_cells():
    torch.manual_seed(0)
    m = SemiDenseMatcher(TINY.matcher)
    x0, x1 = images(1, 48, 64, 0), images(1, 48, 64, 1)
    with torch.no_grad():
        out = m(x0, x1)
    mm = out.matches
    assert mm.mask.sum().item() == out.b.numel() > 0
    # p_r is a pixel of its coarse cell i; p_t within 2 px of the 10x10 window of cell j
    wc = out.coarse_hw[1]
    pr, pt = mm.p_r[0][mm.mask[0]], mm.p_t[0][mm.mask[0]]
    assert torch.equal(pr, pr.round())
    assert torch.equal((pr[:, 1] // 8) * wc + pr[:, 0] // 8, out.i.float())
    jx, jy = (out.j % wc).float() * 8, (out.j // wc).float() * 8
    assert ((pt[:, 0] >= jx - 2) & (pt[:, 0] <= jx + 9) & (pt[:, 1] >= jy - 2)
            & (pt[:, 1] <= jy + 9)).all()
    assert (out.conf.sum(2) <= 1.0 + 1e-5).all()  # dual softmax: rows sum to at most 1


def test_select_spread_spreads_then_fills_by_confidence():
    # 3 matches crowded in the top-left cell (high confidence), 2 elsewhere (low)
    pts = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [3.0, 1.0], [60.0, 40.0], [40.0, 5.0],
                         [0.0, 0.0]]])
    conf = torch.tensor([[0.9, 0.8, 0.7, 0.2, 0.1, 0.99]])
    mask = torch.tensor([[True, True, True, True, True, False]])
    idx, valid = select_spread(pts, conf, mask, 3, (48, 64), cell=16.0)
    assert valid.all()
    assert idx[0].tolist() == [0, 3, 4]  # best of each occupied cell first
    idx, valid = select_spread(pts, conf, mask, 4, (48, 64), cell=16.0)
    assert idx[0].tolist() == [0, 3, 4, 1]  # then the second best of a cell
    idx, valid = select_spread(pts, conf, mask, 8, (48, 64), cell=16.0)
    assert valid[0].tolist() == [True] * 5 + [False] * 3  # fewer than k: padding
    m = Matches(pts, pts + 1, conf, mask).take(idx, valid)
    assert m.mask[0].tolist() == valid[0].tolist() and m.conf[0, 5:].abs().sum() == 0


def test_select_spread_covers_the_image():
    g = torch.Generator().manual_seed(0)
    # 400 matches, half packed in one corner with higher confidence
    pts = torch.cat([torch.rand(1, 200, 2, generator=g) * 20,
                     torch.rand(1, 200, 2, generator=g) * torch.tensor([319.0, 239.0])], 1)
    conf = torch.cat([0.5 + 0.5 * torch.rand(1, 200, generator=g),
                      0.5 * torch.rand(1, 200, generator=g)], 1)
    mask = torch.ones(1, 400, dtype=torch.bool)
    idx, valid = select_spread(pts, conf, mask, 48, (240, 320))
    corner = (pts[0, idx[0], 0] < 20) & (pts[0, idx[0], 1] < 20)
    assert valid.all() and corner.sum().item() <= 4
    top = torch.topk(conf[0], 48).indices
    assert ((pts[0, top, 0] < 20) & (pts[0, top, 1] < 20)).all()  # plain top-k would not


def test_fusion_is_per_match_and_masked():
    fus = FeatureFusion(4, 6, 8)
    G, C = torch.randn(2, 5, 4), torch.randn(2, 5, 6)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    F = fus(G, C, mask)
    assert F.shape == (2, 5, 8) and (F >= 0).all() and F[0, 3:].abs().sum() == 0
    G2 = G.clone()
    G2[0, 4] = 100.0
    G2[1, 0] = 7.0
    F2 = fus(G2, C, mask)
    assert torch.equal(F2[0], F[0]) and torch.equal(F2[1, 1:], F[1, 1:])  # no mixing


def test_gim_gradients_reach_every_parameter():
    gim = make_gim(TINY, seed=0)
    x0, x1, coords, valid = shifted_pair()
    tg = build_targets(coords, valid)
    out = gim.matcher(x0, x1, targets=tg)
    loss, _ = matcher_loss(out, tg)
    pts = torch.rand(1, 9, 2) * torch.tensor([63.0, 47.0])
    _, _, F = gim.tokens_at(gim.pair_features(x0, x1), pts)
    (loss + F.pow(2).mean() + out.matches.p_t.sum() * 0).backward()
    for name, p in gim.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum().item() > 0, name


def test_same_seed_same_outputs():
    x0, x1 = images(1, 48, 64, 0), images(1, 48, 64, 1)
    a, b, c = make_gim(TINY, 3), make_gim(TINY, 3), make_gim(TINY, 4)
    with torch.no_grad():
        oa, ob, oc = a(x0, x1), b(x0, x1), c(x0, x1)
    assert torch.equal(oa.F, ob.F) and torch.equal(oa.matches.p_t, ob.matches.p_t)
    assert torch.equal(oa.all_matches.conf, ob.all_matches.conf)
    assert not torch.equal(oa.all_matches.conf, oc.all_matches.conf)


def test_images_must_be_multiples_of_8():
    m = SemiDenseMatcher(TINY.matcher)
    with pytest.raises(ValueError):
        m(torch.rand(1, 1, 50, 64), torch.rand(1, 1, 50, 64))


# --- supervision -----------------------------------------------------------------------------
def test_correspondence_at_reads_integers_exactly_and_refuses_edges():
    _, _, coords, valid = shifted_pair(dx=3, dy=2)
    b = torch.zeros(1, 3, dtype=torch.long)
    gt, ok = correspondence_at(coords, valid, b, torch.tensor([[[5.0, 7.0], [5.5, 7.25],
                                                               [63.0, 47.0]]]))
    assert torch.allclose(gt[0, :2], torch.tensor([[8.0, 9.0], [8.5, 9.25]]))
    assert ok[0].tolist() == [True, True, False]  # (63, 47) maps outside image1
    edge = coords.clone()
    edge[0, :, 6:] += 10.0  # a depth edge between columns 5 and 6
    _, ok = correspondence_at(edge, valid, b[:, :2], torch.tensor([[[5.5, 7.0], [5.0, 7.0]]]))
    assert ok[0].tolist() == [False, True]


def test_build_targets_and_losses_on_a_known_shift():
    x0, x1, coords, valid = shifted_pair(dx=11, dy=3)
    tg = build_targets(coords, valid)
    hc, wc = 6, 8
    cj = tg.coarse_j[0].reshape(hc, wc)
    # cell (r, c) goes to (r, c + 1) (most pixels move by 11 px: 5 of 8 columns), or none
    assert cj[0, 0].item() == 1 and cj[2, 3].item() == 2 * wc + 4
    assert (cj[:, -1] == -1).all()
    assert tg.fine_gt.shape == (tg.b.numel(), 64, 2) and tg.fine_valid.float().mean() > 0.8
    # window of cell j starts at (8 jx − 1, 8 jy − 1); pixels moved past it are outside
    inside = tg.fine_index >= 0
    assert inside.any() and (~inside).any()
    # losses: finite, differentiable; a perfect log_conf gives a small coarse loss
    perfect = torch.full((1, hc * wc, hc * wc), -30.0)
    rows = torch.nonzero(tg.coarse_j[0] >= 0)[:, 0]
    perfect[0, rows, tg.coarse_j[0, rows]] = 0.0
    assert coarse_loss(perfect, tg.coarse_j).item() < 1e-6
    assert coarse_loss(perfect, tg.coarse_j, "ce").item() < 1e-6
    with pytest.raises(ValueError):
        coarse_loss(perfect, tg.coarse_j, "hinge")
    torch.manual_seed(0)
    m = SemiDenseMatcher(TINY.matcher)
    out = m(x0, x1, targets=tg)
    loss, parts = matcher_loss(out, tg)
    assert torch.isfinite(loss) and set(parts) == {"coarse", "fine1", "fine2"}
    err, ok = match_errors(out.matches, coords, valid)
    assert err.shape == ok.shape == out.matches.mask.shape


def test_no_match_at_all_gives_empty_padded_outputs():
    cfg = replace(TINY, matcher=replace(TINY.matcher, threshold=0.999))
    gim = make_gim(cfg)
    with torch.no_grad():
        out = gim(images(2, 48, 64, 0), images(2, 48, 64, 1))
    assert out.all_matches.mask.shape == (2, 0)
    assert out.F.shape == (2, cfg.k, cfg.token_dim) and not out.matches.mask.any()
    assert out.F.abs().sum().item() == 0.0
