"""A literal loop form of the Slice-Loc forward: the baseline bench_sliceloc.py times
:class:`slicecli.learned.sliceloc.model.SliceLocNet` against. (The tests compare the network with
stored outputs of the public code instead: tests/learned/sliceloc/data/README.md.)

Same modules and weights as the network; only the two batched steps are written out as the
public model describes them: the 2048-d aerial descriptor of each of the 8 x 8 cells one cell at
a time, and at each matching level the whole aerial map rolled by ``-step k`` channels for each
of the 16 bins, its first ``L`` channels compared with the ground descriptor repeated over the
map (cosine similarity).
"""

import torch
import torch.nn.functional as F


def _loop_match(g, x, step):
    L = g.shape[1]
    gmap = g[:, :, None, None].repeat(1, 1, x.shape[2], x.shape[3])
    gnorm = torch.norm(gmap, dim=1, keepdim=True)
    out = []
    for k in range(16):
        win = torch.roll(x, shifts=-k * step, dims=1)[:, :L]
        out.append(torch.sum(gmap * win, dim=1, keepdim=True) / (torch.norm(win, dim=1, keepdim=True) * gnorm))
    return torch.cat(out, dim=1)


def _loop_cells(net, vol):
    rows = []
    for i in range(8):
        row = [net.sat_feature_to_descriptors(vol[:, :, 2 * i:2 * i + 2, 2 * j:2 * j + 2]) for j in range(8)]
        rows.append(torch.stack(row, dim=-1))  # (B, 2048, 8): cells along the width
    return torch.stack(rows, dim=-2)  # (B, 2048, 8, 8)


def loop_forward(net, grd, sat):
    """Outputs of ``net(grd, sat)`` computed the loop way (same tuple order)."""
    from slicecli.learned.backbones import efficientnet_features

    f, _ = efficientnet_features(net.grd_efficientnet, grd)
    g = [getattr(net, f"grd_feature_to_descriptor{k}")(f) for k in range(1, 7)]
    vol, blocks = efficientnet_features(net.sat_efficientnet, sat, keep=True)
    a = _loop_cells(net, vol)
    steps = (128, 64, 32, 16, 8, 8)
    skips = (blocks[15], blocks[10], blocks[4], blocks[2], blocks[0])
    layers = ((net.deconv6, net.conv6), (net.deconv5, net.conv5), (net.deconv4, net.conv4),
              (net.deconv3, net.conv3), (net.deconv2, net.conv2), (net.deconv1, net.conv1))
    scores, x = [], a
    for lvl in range(6):
        s = _loop_match(g[lvl], x, steps[lvl])
        scores.append(s)
        best, _ = torch.max(s, dim=1, keepdim=True)
        x = layers[lvl][0](torch.cat([best, F.normalize(x, p=2, dim=1)], dim=1))
        if lvl < 5:
            x = torch.cat([x, skips[lvl]], dim=1)
        x = layers[lvl][1](x)
    logits = torch.flatten(x, start_dim=1)
    heatmap = torch.reshape(torch.softmax(logits, dim=-1), x.size())
    y = net.deconv6_ori(torch.cat([scores[0], F.normalize(a, p=2, dim=1)], dim=1))
    y = net.conv6_ori(torch.cat([y, skips[0]], dim=1))
    y = net.conv5_ori(torch.cat([net.deconv5_ori(y), skips[1]], dim=1))
    y = net.conv4_ori(torch.cat([net.deconv4_ori(y), skips[2]], dim=1))
    y = net.conv3_ori(torch.cat([net.deconv3_ori(y), skips[3]], dim=1))
    y = net.conv2_ori(torch.cat([net.deconv2_ori(y), skips[4]], dim=1))
    y = F.normalize(net.conv1_ori(net.deconv1_ori(y)), p=2, dim=1)
    return (logits, heatmap, y, *scores)
