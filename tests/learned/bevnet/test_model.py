"""bev-net's differentiable scores are bev's: the template rotation equals bev's cv2 rotation,
the FFT score volume equals the direct NCC sum at every cell (with and without the scene
margin), and the no-match probability is the softmax's extra bin."""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from slicecli.estimators.bev import BevMatcher  # noqa: E402
from slicecli.learned.bevnet.model import (BevNet, BevNetConf, no_match_probability, normalised_templates,  # noqa: E402
                                           score_volume)


def test_rotated_templates_equal_bevs():
    rng = np.random.default_rng(0)
    T = 21
    feat = rng.normal(size=(2, T, T)).astype(np.float64)
    yy, xx = np.mgrid[:T, :T]
    mask = ((yy < 10) & (np.abs(xx - 10) < yy * 0 + 8)).astype(np.float32)  # a footprint ahead (north)
    for az in (0.0, 30.0, 90.0, 217.5):
        ref, nm_ref = BevMatcher.rotated(feat.astype(np.float32), mask, az)
        t, nm = normalised_templates(torch.from_numpy(feat)[None], torch.from_numpy(mask).double(),
                                     torch.tensor([az], dtype=torch.float64))
        assert int(nm[0]) == nm_ref, f"{az} deg: the rotated mask differs from bev's"
        # cv2's bilinear warp uses 5-bit fixed-point weights (1/32): a difference of a few 1e-2
        # of a unit-norm template's largest entries, none in the mask's support
        assert np.abs(t[0].numpy() - ref).max() < 0.03 * np.abs(ref).max(), f"{az} deg: not bev's rotation"
        assert np.corrcoef(t[0].numpy().ravel(), ref.ravel())[0, 1] > 0.999


@pytest.mark.parametrize("margin", [0, 3])
def test_fft_score_volume_is_the_direct_ncc(margin):
    rng = np.random.default_rng(1)
    C, Sc, T = 2, 9, 5
    R = (T - 1) // 2
    tile = rng.normal(size=(C, Sc, Sc))
    tmpl = rng.normal(size=(3, C, T, T))
    nm = np.array([25.0, 16.0, 4.0])
    vol = score_volume(torch.from_numpy(tile), torch.from_numpy(tmpl), torch.from_numpy(nm), margin).numpy()
    assert vol.shape == (3, Sc + 2 * margin, Sc + 2 * margin)
    P = np.pad(tile, ((0, 0), (R + margin, R + margin), (R + margin, R + margin)))
    for k in range(3):
        for y in range(Sc + 2 * margin):
            for x in range(Sc + 2 * margin):
                # camera at tile cell (y - margin, x - margin): template centred there
                direct = (P[:, y:y + T, x:x + T] * tmpl[k]).sum() / math.sqrt(nm[k])
                assert abs(vol[k, y, x] - direct) < 1e-9 * (1 + abs(direct)), f"cell {(k, y, x)}"


def test_no_match_probability_is_the_extra_softmax_bin():
    torch.manual_seed(0)
    net = BevNet(BevNetConf())
    z = torch.randn(5, 40, dtype=torch.float64) * 3
    b = float(net.no_match_logit().detach())
    assert math.isclose(b, 12.0, rel_tol=1e-6), "the no-match logit starts at 12 (module doc)"
    full = torch.softmax(torch.cat([z, torch.full((5, 1), b, dtype=torch.float64)], 1), 1)[:, -1]
    p = no_match_probability(torch.logsumexp(z, 1), b)
    assert torch.allclose(p, full, atol=1e-12), "p(no match) must be the softmax's extra bin"


@pytest.mark.parametrize("dilations", [(1, 2, 1), (1, 2, 4, 2, 1), (3,)])
def test_branch_receptive_field_is_one_plus_twice_the_dilations(dilations):
    """A point of the input reaches exactly ``1 + 2 sum(dilations)`` cells of the output's body
    (all weights positive, so nothing cancels): a wrong padding or dilation changes the support."""
    from slicecli.learned.bevnet.model import Branch

    b = Branch(4, 2, dilations)
    with torch.no_grad():
        for m in b.body:
            if isinstance(m, torch.nn.Conv2d):
                m.weight.fill_(0.1)
                m.bias.zero_()
        x = torch.zeros(1, 3, 41, 41)
        x[0, :, 20, 20] = 1.0
        y = b.body(x)[0, 0]
    assert y.shape == (41, 41)
    cols = torch.nonzero(y[20] > 0).ravel()
    assert int(cols.max() - cols.min()) + 1 == 1 + 2 * sum(dilations)


def test_conf_dilations_from_a_list_and_a_checkpoint_dict():
    """``--set dilations=[1,2,4]`` (a JSON list), a stored conf (its tuple or list) and one
    without the key (the 3-layer default) give the same tuple; a bad value is one error naming
    the key, not a TypeError from the layer loop."""
    from slicecli.config import parse_kv
    from slicecli.errors import SlicecliError

    assert BevNetConf.from_dict(parse_kv(["dilations=[1,2,4]"], "--set")).dilations == (1, 2, 4)
    c = BevNetConf.from_dict({"hidden": 8})
    assert c.dilations == (1, 2, 1) and BevNetConf.from_dict(c.to_dict()) == c
    assert BevNetConf.from_dict({**c.to_dict(), "dilations": [1, 2, 1]}) == c
    for bad in ("1,2", 2, [0, 1], [], [1.5], [True]):
        with pytest.raises(SlicecliError, match="dilations"):
            BevNetConf.from_dict({"dilations": bad})
