"""LMDrive's Memfuser vision encoder (`memfuser_baseline_e1d3_return_feature`), inference only.

Follows opendilab/LMDrive vision_encoder/timm/models/memfuser.py; module names match the
`vision-encoder-r50.pth.tar` state_dict (see edge/weights/vision_ckpt.py for the keys of
its training-only heads, which are not built here). Tensors are batch-first inside
([B, L, C]); LMDrive is sequence-first, the arithmetic is the same.

Dropout is off. BatchNorm trains in train mode (the perception stage, training/perception.py)
and uses its running statistics in eval mode, as everywhere else (the encoder is frozen
after that stage, as LMDrive's `disabled_train` keeps it).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from edge.config import FRONT_SIZE, SIDE_SIZE, VisionConfig
from edge.model.pointpillars import LidarModel
from edge.model.resnet import ResNetD

N_VIEWS = 5            # front, left, right, focus ("rgb_center"), rear
BACKBONE_STRIDE = 32   # ResNet-D trunk: camera tokens are (size / 32)^2 per view
N_EXTRA_QUERIES = 6    # 1 traffic-light/stop-sign query + 5 waypoint queries
# global_embed columns per view (LMDrive uses column 5 for the rear view; 4 is unused).
GLOBAL_EMBED_COLUMN = (0, 1, 2, 3, 5)


class PositionEmbeddingSine(nn.Module):
    """DETR sine encoding over an h x w grid, normalised to (0, 2pi]: -> [1, 2F, h, w]."""

    def __init__(self, num_pos_feats: int, temperature: float = 10000.0):
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature
        self.scale = 2 * math.pi

    def forward(self, h: int, w: int, device: torch.device | None = None) -> torch.Tensor:
        eps = 1e-6
        y = torch.arange(1, h + 1, dtype=torch.float32, device=device)[:, None].expand(h, w)
        x = torch.arange(1, w + 1, dtype=torch.float32, device=device)[None, :].expand(h, w)
        y = y / (h + eps) * self.scale
        x = x / (w + eps) * self.scale
        dim_t = torch.arange(self.num_pos_feats, dtype=torch.float32, device=device)
        dim_t = self.temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor")
                                     / self.num_pos_feats)
        pos_x = x[:, :, None] / dim_t                                        # [h, w, F]
        pos_y = y[:, :, None] / dim_t
        pos_x = torch.stack((pos_x[..., 0::2].sin(), pos_x[..., 1::2].cos()), 3).flatten(2)
        pos_y = torch.stack((pos_y[..., 0::2].sin(), pos_y[..., 1::2].cos()), 3).flatten(2)
        return torch.cat((pos_y, pos_x), 2).permute(2, 0, 1).unsqueeze(0)   # [1, 2F, h, w]


class ErfGELU(nn.Module):
    """Exact (erf) GELU, as nn.GELU(). Eager runs F.gelu (one fused kernel). Under ONNX
    export it is written x * 0.5 * (1 + erf(x / sqrt 2)), the operand order onnxruntime's
    GeluFusion matches (one Gelu node, ~3x faster than 5 elementwise passes); torchlib
    writes F.gelu as x * (0.5 * (1 + erf)), which it leaves unfused. Same function either
    way (within 1 ulp), so this switch changes speed only."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.onnx.is_in_onnx_export():
            return x * 0.5 * (1.0 + torch.erf(x / math.sqrt(2.0)))
        return F.gelu(x)


class MultiheadAttention(nn.Module):
    """nn.MultiheadAttention's parameters (in_proj_weight/bias, out_proj), batch-first.

    When q is k (decoder self-attention) or q is k is v (encoder), the shared input goes
    through one wider projection (one GEMM reading it once) instead of two or three.
    """

    def __init__(self, dim: int, n_heads: int):
        super().__init__()
        self.n_heads = n_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        b, lq, d = q.shape
        lk = k.shape[1]
        w, bias = self.in_proj_weight, self.in_proj_bias                         # [3d, d] [3d]
        if q is k and k is v:
            q, k, v = F.linear(q, w, bias).split(d, -1)
        elif q is k:
            q, k = F.linear(q, w[:2 * d], bias[:2 * d]).split(d, -1)
            v = F.linear(v, w[2 * d:], bias[2 * d:])
        else:
            q = F.linear(q, w[:d], bias[:d])
            k = F.linear(k, w[d:2 * d], bias[d:2 * d])
            v = F.linear(v, w[2 * d:], bias[2 * d:])
        hd = d // self.n_heads
        q = q.reshape(b, lq, self.n_heads, hd).transpose(1, 2)                  # [B, h, Lq, hd]
        k = k.reshape(b, lk, self.n_heads, hd).transpose(1, 2)
        v = v.reshape(b, lk, self.n_heads, hd).transpose(1, 2)
        o = F.scaled_dot_product_attention(q, k, v)                              # [B, h, Lq, hd]
        return self.out_proj(o.transpose(1, 2).reshape(b, lq, d))


class TransformerEncoderLayer(nn.Module):
    """Post-norm self-attention + GELU FFN (LMDrive's forward_post; no pos for memory)."""

    def __init__(self, dim: int, n_heads: int, ffn: int):
        super().__init__()
        self.self_attn = MultiheadAttention(dim, n_heads)
        self.linear1 = nn.Linear(dim, ffn)
        self.linear2 = nn.Linear(ffn, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.activation = ErfGELU()

    def forward(self, src: torch.Tensor) -> torch.Tensor:
        src = self.norm1(src + self.self_attn(src, src, src))
        return self.norm2(src + self.linear2(self.activation(self.linear1(src))))


class TransformerDecoderLayer(nn.Module):
    """Post-norm: self-attn (q = k = tgt + query_pos), cross-attn to memory, GELU FFN."""

    def __init__(self, dim: int, n_heads: int, ffn: int):
        super().__init__()
        self.self_attn = MultiheadAttention(dim, n_heads)
        self.multihead_attn = MultiheadAttention(dim, n_heads)
        self.linear1 = nn.Linear(dim, ffn)
        self.linear2 = nn.Linear(ffn, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.activation = ErfGELU()

    def forward(self, tgt: torch.Tensor, memory: torch.Tensor, query_pos: torch.Tensor):
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.self_attn(q, q, tgt))
        tgt = self.norm2(tgt + self.multihead_attn(tgt + query_pos, memory, memory))
        return self.norm3(tgt + self.linear2(self.activation(self.linear1(tgt))))


class TransformerEncoder(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.layers = nn.ModuleList(TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.ffn_dim)
                                    for _ in range(cfg.enc_layers))

    def forward(self, src: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            src = layer(src)
        return src


class TransformerDecoder(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.layers = nn.ModuleList(TransformerDecoderLayer(cfg.d_model, cfg.n_heads, cfg.ffn_dim)
                                    for _ in range(cfg.dec_layers))
        self.norm = nn.LayerNorm(cfg.d_model)

    def forward(self, tgt, memory, query_pos):
        for layer in self.layers:
            tgt = layer(tgt, memory, query_pos)
        return self.norm(tgt)


class HybridEmbed(nn.Module):
    """1x1 conv on the backbone's last stage (`rgb_patch_embed.proj`).

    LMDrive's HybridEmbed also holds the backbone, so its checkpoint repeats every
    `rgb_backbone.*` tensor under `rgb_patch_embed.backbone.*`; here the backbone is run
    by the encoder and the repeat is checked and skipped at load time.
    """

    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(in_dim, dim, 1)

    def forward(self, feat: torch.Tensor):
        x = self.proj(feat)                                   # [B, C, h, w]
        return x, x.mean((2, 3))[:, :, None]                  # tokens, global [B, C, 1]


class VisionEncoder(nn.Module):
    """Memfuser: 5 camera views + LiDAR + speed -> 106 tokens per frame.

    forward(front [B,3,224,224], left, right, rear, focus [B,3,128,128], lidar [B,N,4] f32,
    lidar_cells [B,N] int64 (PointPillarNet.pillar_cells), speed [B,1] m/s) -> [B, 106, d_model]: the 10 x 10 average-pooled
    BEV decoder outputs (row-major), then the traffic-light query, then the 5 waypoint
    queries (LMDrive's `return_feature` output).
    """

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        d = cfg.d_model
        if cfg.bev_size % cfg.bev_pool:
            raise ValueError("bev_size must be a multiple of bev_pool")
        self.cfg = cfg
        self.num_features = d                                  # LMDrive attribute (ln_vision width)
        self.rgb_backbone = ResNetD(cfg.resnet_layers, cfg.resnet_widths, cfg.resnet_stem_width)
        self.lidar_backbone = LidarModel(cfg)
        self.rgb_patch_embed = HybridEmbed(cfg.resnet_out, d)
        self.global_embed = nn.Parameter(torch.zeros(1, d, 6))
        self.view_embed = nn.Parameter(torch.zeros(1, d, N_VIEWS, 1))
        self.query_pos_embed = nn.Parameter(torch.zeros(1, d, N_EXTRA_QUERIES))
        self.query_embed = nn.Parameter(torch.zeros(N_EXTRA_QUERIES, 1, d))
        self.position_encoding = PositionEmbeddingSine(d // 2)
        # The sine encodings depend only on the fixed grid sizes: computed once here, not
        # per frame (and not left for the exporter to fold). Non-persistent, so the
        # state_dict keeps LMDrive's keys. [1, C, h, w] camera grids; BEV [1, s*s, C].
        front, side = FRONT_SIZE // BACKBONE_STRIDE, SIDE_SIZE // BACKBONE_STRIDE
        s = cfg.bev_size
        self.register_buffer("pos_front", self.position_encoding(front, front), persistent=False)
        self.register_buffer("pos_side", self.position_encoding(side, side), persistent=False)
        self.register_buffer("pos_bev", self.position_encoding(s, s).flatten(2).transpose(1, 2),
                             persistent=False)
        self.encoder = TransformerEncoder(cfg)
        self.decoder = TransformerDecoder(cfg)
        self.velocity_fc = nn.Linear(1, d)
        for p in (self.global_embed, self.view_embed, self.query_embed, self.query_pos_embed):
            nn.init.uniform_(p)                                # LMDrive reset_parameters
        self.eval()

    def grid_pos(self, h: int, w: int, device: torch.device) -> torch.Tensor:
        """Sine encoding [1, C, h, w] of an h x w token grid (precomputed for the sensor sizes)."""
        for pos in (self.pos_front, self.pos_side):
            if pos.shape[-2:] == (h, w):
                return pos
        return self.position_encoding(h, w, device)

    def view_tokens(self, images: torch.Tensor, views: tuple[int, ...]) -> torch.Tensor:
        """images [V*B, 3, H, W] of views `views` (view-major) -> [B, V*(h*w+1), C]."""
        tokens, glob = self.rgb_patch_embed(self.rgb_backbone(images))   # [VB,C,h,w] [VB,C,1]
        n_v = len(views)
        vb, c, h, w = tokens.shape
        b = vb // n_v
        pos = self.grid_pos(h, w, tokens.device)                         # [1, C, h, w]
        out = []
        for i, v in enumerate(views):
            t = tokens[i * b:(i + 1) * b] + self.view_embed[:, :, v:v + 1, :] + pos
            g = (glob[i * b:(i + 1) * b] + self.view_embed[:, :, v, :]
                 + self.global_embed[:, :, GLOBAL_EMBED_COLUMN[v]:GLOBAL_EMBED_COLUMN[v] + 1])
            out += [t.flatten(2).transpose(1, 2), g.transpose(1, 2)]     # [B,h*w,C] [B,1,C]
        return torch.cat(out, 1)

    def forward(self, front, left, right, rear, focus, lidar, lidar_cells, speed):
        return self.pool(self.decode(front, left, right, rear, focus, lidar, lidar_cells, speed))

    def pool(self, hs: torch.Tensor) -> torch.Tensor:
        """decode()'s queries [B, s*s + 6, C] -> the 106 visual tokens [B, 106, C]."""
        b, s = hs.shape[0], self.cfg.bev_size
        n_bev = s * s
        k = s // self.cfg.bev_pool
        grid = hs[:, :n_bev].transpose(1, 2).reshape(b, -1, s, s)
        pooled = F.avg_pool2d(grid, k).flatten(2).transpose(1, 2)         # [B, 100, C]
        return torch.cat([pooled, hs[:, n_bev:n_bev + N_EXTRA_QUERIES]], 1)   # [B, 106, C]

    def decode(self, front, left, right, rear, focus, lidar, lidar_cells, speed):
        """The decoder's outputs before pooling [B, s*s + 6, C]: the BEV queries (row-major
        in the cropped grid, row 0 the farthest ahead) then the light and the 5 waypoint
        queries. The perception stage's heads read these (training/perception.py)."""
        # Memory order as LMDrive: front, left, right, focus, rear; each h*w tokens + global.
        memory = torch.cat([self.view_tokens(front, (0,)),
                            self.view_tokens(torch.cat([left, right, focus, rear]), (1, 2, 3, 4))],
                           1)                                             # [B, 118, C]
        memory = self.encoder(memory)
        bev = self.lidar_backbone(lidar, lidar_cells)                     # [B, C, 50, 50]
        s = bev.shape[-1]
        bev_pos = (self.pos_bev if self.pos_bev.shape[1] == s * s else             # [1,2500,C]
                   self.position_encoding(s, s, bev.device).flatten(2).transpose(1, 2))
        bev = bev.flatten(2).transpose(1, 2) + bev_pos
        queries = self.query_embed.transpose(0, 1) + self.velocity_fc(speed)[:, None, :]  # [B,6,C]
        tgt = torch.cat([bev, queries], 1)                                # [B, 2506, C]
        query_pos = torch.cat([bev_pos, self.query_pos_embed.transpose(1, 2)], 1)
        return self.decoder(tgt, memory, query_pos)                       # [B, 2506, C]
