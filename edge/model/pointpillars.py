"""LMDrive's PointPillars LiDAR branch (`lidar_backbone.*`), rewritten for fixed shapes.

LMDrive (vision_encoder/timm/models/pointpillar.py) filters points with boolean indexing,
groups them with `unique(dim=0)` and uses torch_scatter. Here every one of the N input
points stays in the graph: its pillar cell comes in as an integer input (-1: padding or
outside the grid, see PointPillarNet.pillar_cells), a validity mask zeroes the invalid ones, pillars are the cells of a fixed [B, G*G] table, means come from
scatter_add and the per-pillar max from scatter_reduce('amax') into zeros. Features are
post-ReLU (>= 0), so a zero start equals LMDrive's max over the pillar's points and its
zero canvas at empty cells. No nonzero, no data-dependent shape: exportable to ONNX.

Kept LMDrive quirks (the checkpoint was trained with them):
- canvas row = G-1 - x index, column = y index;
- the "centre" features use the cell corner and swap the axes:
  x_c = y_index / ppm + x_min, y_c = x_index / ppm + y_min.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from edge.config import VisionConfig

POINT_DECORATIONS = 9    # x, y, z, i, xyz - pillar mean (3), x - x_c, y - y_c
BN_EPS = 1e-3            # ConvBackbone norm_cfg eps (momentum is training-only)


class DynamicPointNet(nn.Module):
    """(Linear -> BatchNorm1d -> ReLU) x len(widths) per point: `net.{0,1,3,4}`."""

    def __init__(self, num_input: int, widths: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        for w in widths:
            layers += [nn.Linear(num_input, w), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            num_input = w
        self.net = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        b, n, f = points.shape
        return self.net(points.reshape(b * n, f)).reshape(b, n, -1)    # [B, N, C]

    def channels_first(self, points: torch.Tensor) -> torch.Tensor:
        """The same net on [B, F, N] -> [B, C, N]: each Linear as a 1-wide conv1d
        (BatchNorm1d and ReLU take [B, C, N] as they are)."""
        x = points
        for m in self.net:
            x = F.conv1d(x, m.weight[:, :, None], m.bias) if isinstance(m, nn.Linear) else m(x)
        return x


class PointPillarNet(nn.Module):
    """lidar [B, N, 4], cells [B, N] int64 (pillar_cells) -> pillar canvas [B, C, G, G]
    (G = grid cells)."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.min_x, self.max_x = cfg.x_range
        self.min_y, self.max_y = cfg.y_range
        self.ppm = cfg.pixels_per_metre
        self.grid = cfg.grid_size
        if int((self.max_y - self.min_y) * self.ppm) != self.grid:
            raise ValueError("PointPillarNet needs a square grid (x and y spans equal)")
        self.point_net = DynamicPointNet(POINT_DECORATIONS, (cfg.pillar_features,) * 2)

    def pillar_cells(self, lidar: torch.Tensor, num_points: torch.Tensor) -> torch.Tensor:
        """lidar [B, N, 4], num_points [B] -> cell [B, N] int64, row-major in the canvas,
        -1 for a point that is padding (index >= num_points) or outside the grid. The
        runtime computes the same cells on the host (edge.sensors.lidar_cells, float32
        like this): the graphs get them as an integer input."""
        x, y = lidar[..., 0], lidar[..., 1]
        n = lidar.shape[1]
        valid = (torch.arange(n, device=lidar.device)[None, :] < num_points[:, None])
        valid = valid & (x >= self.min_x) & (x < self.max_x) & (y >= self.min_y) & (y < self.max_y)
        # LMDrive: ((x, y) - (min_x, min_y)) * ppm then .long(); the clamp keeps the float
        # edge x -> max_x in.
        ix = torch.floor(torch.clamp((x - self.min_x) * self.ppm, 0, self.grid - 1)).long()
        iy = torch.floor(torch.clamp((y - self.min_y) * self.ppm, 0, self.grid - 1)).long()
        return torch.where(valid, (self.grid - 1 - ix) * self.grid + iy, -1)

    def forward(self, lidar: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        # Channel-first [B, F, N] throughout: masks broadcast over whole N-long rows and the
        # canvas comes out [B, C, G*G] without a transpose. Point-major [B, N, F] with
        # [B, N, 1] masks is the same arithmetic, but onnxruntime walks such broadcasts in
        # 1-3 element spans and its ScatterElements(max) is ~8x slower on that layout
        # (the pillar stage took ~100 ms of a 2-core frame that way, ~20 ms now).
        # Every index below is integer arithmetic on `cells` (no float op between the
        # points and a scatter index: a bf16 or fp16 backend cannot break it).
        b, n, _ = lidar.shape
        g = self.grid
        cells_n = g * g
        valid = (cells >= 0) & (cells < cells_n)                              # [B, N]
        cell = torch.where(valid, cells, 0)                                   # invalid -> 0, masked
        ix = (g - 1 - torch.div(cell, g, rounding_mode="floor")).to(lidar.dtype)   # [B, N]
        iy = torch.remainder(cell, g).to(lidar.dtype)
        vmask = valid.unsqueeze(1)                                            # [B, 1, N]
        pts = torch.where(vmask, lidar.transpose(1, 2)[:, :4], 0.0)           # [B, 4, N]
        xyz = pts[:, :3]
        # Pillar mean of xyz over its valid points (sums and count in one scatter), gathered
        # back to every point.
        idx = cell.unsqueeze(1)                                               # [B, 1, N]
        acc = torch.cat([xyz, valid.to(lidar.dtype).unsqueeze(1)], 1)         # [B, 4, N]
        sums = torch.zeros(b, 4, cells_n, dtype=lidar.dtype, device=lidar.device)
        sums = torch.gather(sums.scatter_add(2, idx.expand(b, 4, n), acc), 2,
                            idx.expand(b, 4, n))                              # [B, 4, N]
        mean = sums[:, :3] / sums[:, 3:].clamp(min=1)
        x_c = iy.unsqueeze(1) / self.ppm + self.min_x                         # LMDrive's swap
        y_c = ix.unsqueeze(1) / self.ppm + self.min_y
        decorated = torch.cat([pts, xyz - mean, xyz[:, :1] - x_c, xyz[:, 1:2] - y_c], 1)
        feat = self.point_net.channels_first(decorated)                       # [B, C, N] >= 0
        feat = torch.where(vmask, feat, 0.0)
        c = feat.shape[1]
        canvas = torch.zeros(b, c, cells_n, dtype=feat.dtype, device=feat.device)
        canvas = canvas.scatter_reduce(2, idx.expand(b, c, n), feat,
                                       reduce="amax", include_self=True)     # [B, C, G*G]
        return canvas.reshape(b, c, self.grid, self.grid)                    # [B, C, G, G]


def conv_block(c_in: int, c_out: int, n: int, stride: int) -> nn.Sequential:
    """n x (3x3 Conv -> ReLU -> BN), the first with `stride`: indices 0/2, 3/5, ..."""
    layers: list[nn.Module] = []
    for i in range(n):
        layers += [nn.Conv2d(c_in if i == 0 else c_out, c_out, 3, stride if i == 0 else 1, 1,
                             bias=False),
                   nn.ReLU(inplace=True), nn.BatchNorm2d(c_out, eps=BN_EPS)]
    return nn.Sequential(*layers)


def up_block(c_in: int, c_out: int, kernel: int, stride: int, padding: int = 0,
             output_padding: int = 0) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(c_in, c_out, kernel, stride, padding, output_padding, bias=False),
        nn.ReLU(inplace=True), nn.BatchNorm2d(c_out, eps=BN_EPS))


class ConvBackbone(nn.Module):
    """[B, C, G, G] -> [B, 3 * up, G/2, G/2]: three strided blocks, three upconvs, concat."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        c1, c2, c3 = cfg.lidar_channels
        n1, n2, n3 = cfg.lidar_layers
        up = cfg.lidar_up_channels
        self.conv1 = conv_block(cfg.pillar_features, c1, n1, 2)    # G/2
        self.conv2 = conv_block(c1, c2, n2, 2)                     # G/4
        self.conv3 = conv_block(c2, c3, n3, 2)                     # G/8
        self.upconv1 = up_block(c1, up, 1, 1)                      # G/2 -> G/2
        self.upconv2 = up_block(c2, up, 4, 2, 1)                   # G/4 -> G/2
        self.upconv3 = up_block(c3, up, 4, 4, 1, 2)                # G/8 -> G/2
        self.output = conv_block(3 * up, 3 * up, 1, 1)

    def forward(self, x: torch.Tensor, window: tuple[int, int] | None = None) -> torch.Tensor:
        """x [B, C, G, G] -> [B, 3*up, G/2, G/2], or only rows and columns [lo, hi) of it
        when `window` = (lo, hi): same values, computed on the window alone (the output
        3x3 conv reads the window plus a 1-cell border, zero-padded where that leaves the map).
        """
        x1 = self.conv1(x)
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        if window is None:
            u = torch.cat([self.upconv1(x1), self.upconv2(x2), self.upconv3(x3)], 1)
            return self.output(u)
        size = x1.shape[-1]
        lo, hi = window[0] - 1, window[1] + 1                     # + the 3x3 conv's border
        a, b = max(lo, 0), min(hi, size)
        u = torch.cat([self.upconv1(x1[:, :, a:b, a:b]),          # 1x1, stride 1: pointwise
                       self.upconv2(x2)[:, :, a:b, a:b], self.upconv3(x3)[:, :, a:b, a:b]], 1)
        if (a - lo) or (hi - b):
            u = F.pad(u, (a - lo, hi - b, a - lo, hi - b))
        conv, act, bn = self.output                               # conv_block(.., 1, 1)
        return bn(act(F.conv2d(u, conv.weight, conv.bias, 1, 0)))


class LidarModel(nn.Module):
    """lidar [B, N, 4], cells [B, N] -> BEV [B, d_model, bev, bev] (1 m cells, 50 x 50)."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.point_pillar_net = PointPillarNet(cfg)
        self.backbone = ConvBackbone(cfg)
        self.reduce_size = nn.Conv2d(3 * cfg.lidar_up_channels, cfg.d_model, 2, 2)   # G/4
        reduced = cfg.grid_size // 4
        self.crop = ((reduced - cfg.bev_size) // 2, (reduced + cfg.bev_size) // 2)   # 5:55

    def forward(self, lidar: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        # reduce_size (k2, s2) then crop [a:b] == reduce_size on rows/cols [2a, 2b) of the
        # backbone output: only that window is computed (100^2 of 120^2 cells for smol).
        a, b = self.crop
        x = self.backbone(self.point_pillar_net(lidar, cells), (2 * a, 2 * b))
        return self.reduce_size(x)
