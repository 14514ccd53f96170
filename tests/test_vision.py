"""Memfuser vision encoder: LMDrive key names and loading, LiDAR masking and pillar parity
with LMDrive's algorithm, point-order invariance, ONNX export, smol size."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from edge.config import MAX_POINTS, SMOL_LMDRIVE, TINY, VISUAL_TOKENS
from edge.model.vision import MultiheadAttention, PositionEmbeddingSine, VisionEncoder
from edge.weights.checkpoint import CheckpointError
from edge.weights.vision_ckpt import load_vision_encoder

CFG = TINY.vision
D = CFG.d_model
SENSORS = ("front", "left", "right", "rear", "focus", "lidar", "lidar_cells", "speed")


def make_encoder(seed: int = 0, cfg=CFG) -> VisionEncoder:
    torch.manual_seed(seed)
    enc = VisionEncoder(cfg)
    with torch.no_grad():   # default BN stats (0, 1) and LN (1, 0) would hide mistakes
        for name, b in enc.named_buffers():
            if name.endswith("running_mean"):
                b.normal_(0, 0.1)
            elif name.endswith("running_var"):
                b.uniform_(0.5, 1.5)
        for name, p in enc.named_parameters():
            if "norm" in name or ".bn" in name:
                p.add_(0.1 * torch.randn_like(p))
    return enc


def random_lidar(g: torch.Generator, batch: int, n_valid: int) -> torch.Tensor:
    """[B, 40000, 4]: half the points clustered (several per pillar), some off the grid,
    zeros after n_valid (as edge/sensors.py pads)."""
    pts = torch.zeros(batch, MAX_POINTS, 4)
    half = n_valid // 2
    pts[:, :half, 0] = torch.rand(batch, half, generator=g) * 8 - 4        # dense 8 x 8 m
    pts[:, :half, 1] = torch.rand(batch, half, generator=g) * 8 - 4
    rest = n_valid - half
    pts[:, half:n_valid, 0] = torch.rand(batch, rest, generator=g) * 70 - 30   # x in [-30, 40)
    pts[:, half:n_valid, 1] = torch.rand(batch, rest, generator=g) * 70 - 35   # y in [-35, 35)
    pts[:, :n_valid, 2] = torch.randn(batch, n_valid, generator=g)
    pts[:, :n_valid, 3] = torch.rand(batch, n_valid, generator=g)
    return pts


def sensors(seed: int = 1, batch: int = 1, n_valid: int = 20000) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    side = lambda: torch.randn(batch, 3, 128, 128, generator=g)
    return dict(front=torch.randn(batch, 3, 224, 224, generator=g), left=side(), right=side(),
                rear=side(), focus=side(), lidar=random_lidar(g, batch, n_valid),
                num_points=torch.full((batch,), n_valid, dtype=torch.int64),
                speed=torch.rand(batch, 1, generator=g) * 10)


def with_cells(enc: VisionEncoder, x: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """x (num_points) + lidar_cells, as the runtime's preprocessing computes them."""
    cells = enc.lidar_backbone.point_pillar_net.pillar_cells(x["lidar"], x["num_points"])
    return dict(x, lidar_cells=cells)


def run(enc: VisionEncoder, x: dict[str, torch.Tensor]) -> torch.Tensor:
    x = with_cells(enc, x)
    with torch.no_grad():
        return enc(*(x[k] for k in SENSORS))


@pytest.fixture(scope="module")
def enc() -> VisionEncoder:
    return make_encoder()


@pytest.fixture(scope="module")
def base(enc):
    x = sensors()
    return x, run(enc, x)


# LMDrive's Memfuser keys, written out from its code (memfuser.py, pointpillar.py, timm
# resnet50d features_only), independently of edge.model --------------------------------

def lmdrive_encoder_keys(cfg) -> list[str]:
    keys: list[str] = []
    conv = lambda p, bias=False: keys.extend([f"{p}.weight"] + ([f"{p}.bias"] if bias else []))
    bn = lambda p: keys.extend(f"{p}.{s}" for s in
                               ("weight", "bias", "running_mean", "running_var", "num_batches_tracked"))
    r = "rgb_backbone"
    conv(f"{r}.conv1.0"), bn(f"{r}.conv1.1"), conv(f"{r}.conv1.3"), bn(f"{r}.conv1.4")
    conv(f"{r}.conv1.6"), bn(f"{r}.bn1")
    inplanes = 2 * cfg.resnet_stem_width
    for i, (n, w) in enumerate(zip(cfg.resnet_layers, cfg.resnet_widths)):
        for j in range(n):
            p = f"{r}.layer{i + 1}.{j}"
            for k in (1, 2, 3):
                conv(f"{p}.conv{k}"), bn(f"{p}.bn{k}")
            if j == 0 and (i > 0 or inplanes != 4 * w):
                conv(f"{p}.downsample.1"), bn(f"{p}.downsample.2")
        inplanes = 4 * w
    conv("rgb_patch_embed.proj", bias=True)
    lb = "lidar_backbone"
    for i in (0, 3):
        conv(f"{lb}.point_pillar_net.point_net.net.{i}", bias=True), bn(f"{lb}.point_pillar_net.point_net.net.{i + 1}")
    for name, n in zip(("conv1", "conv2", "conv3"), cfg.lidar_layers):
        for k in range(n):
            conv(f"{lb}.backbone.{name}.{3 * k}"), bn(f"{lb}.backbone.{name}.{3 * k + 2}")
    for name in ("upconv1", "upconv2", "upconv3", "output"):
        conv(f"{lb}.backbone.{name}.0"), bn(f"{lb}.backbone.{name}.2")
    conv(f"{lb}.reduce_size", bias=True)
    keys += ["global_embed", "view_embed", "query_pos_embed", "query_embed"]
    attn = lambda p: keys.extend([f"{p}.in_proj_weight", f"{p}.in_proj_bias",
                                  f"{p}.out_proj.weight", f"{p}.out_proj.bias"])
    for i in range(cfg.enc_layers):
        p = f"encoder.layers.{i}"
        attn(f"{p}.self_attn")
        for m in ("linear1", "linear2", "norm1", "norm2"):
            conv(f"{p}.{m}", bias=True)
    for i in range(cfg.dec_layers):
        p = f"decoder.layers.{i}"
        attn(f"{p}.self_attn"), attn(f"{p}.multihead_attn")
        for m in ("linear1", "linear2", "norm1", "norm2", "norm3"):
            conv(f"{p}.{m}", bias=True)
    conv("decoder.norm", bias=True), conv("velocity_fc", bias=True)
    return keys


def lmdrive_training_heads(d: int) -> dict[str, torch.Tensor]:
    """Memfuser's heads that the checkpoint carries but inference does not use."""
    shapes = {"waypoints_generator.gru.weight_ih_l0": (192, d),
              "waypoints_generator.gru.weight_hh_l0": (192, 64),
              "waypoints_generator.gru.bias_ih_l0": (192,),
              "waypoints_generator.gru.bias_hh_l0": (192,),
              "waypoints_generator.encoder.weight": (64, 2), "waypoints_generator.encoder.bias": (64,),
              "waypoints_generator.decoder.weight": (2, 64), "waypoints_generator.decoder.bias": (2,),
              "traffic_light_pred_head.weight": (2, d), "traffic_light_pred_head.bias": (2,),
              "stop_sign_head.weight": (2, d), "stop_sign_head.bias": (2,),
              "traffic_pred_head.0.weight": (64, d + 32), "traffic_pred_head.0.bias": (64,),
              "traffic_pred_head.2.weight": (8, 64), "traffic_pred_head.2.bias": (8,)}
    return {k: torch.randn(s) for k, s in shapes.items()}


def lmdrive_state_dict(enc: VisionEncoder) -> dict[str, torch.Tensor]:
    """What timm saves for Memfuser: encoder + duplicated backbone + training heads."""
    state = {k: v.clone() for k, v in enc.state_dict().items()}
    state.update({"rgb_patch_embed.backbone." + k[len("rgb_backbone."):]: v
                  for k, v in list(state.items()) if k.startswith("rgb_backbone.")})
    state.update(lmdrive_training_heads(enc.cfg.d_model))
    return state


def test_state_dict_names_and_shapes_are_lmdrives(enc):
    sd = enc.state_dict()
    assert sorted(sd) == sorted(lmdrive_encoder_keys(CFG))
    assert sd["global_embed"].shape == (1, D, 6)
    assert sd["view_embed"].shape == (1, D, 5, 1)
    assert sd["query_pos_embed"].shape == (1, D, 6)
    assert sd["query_embed"].shape == (6, 1, D)
    assert sd["velocity_fc.weight"].shape == (D, 1)
    assert sd["encoder.layers.0.self_attn.in_proj_weight"].shape == (3 * D, D)
    assert sd["lidar_backbone.point_pillar_net.point_net.net.0.weight"].shape == (CFG.pillar_features, 9)
    assert sd["lidar_backbone.reduce_size.weight"].shape == (D, 3 * CFG.lidar_up_channels, 2, 2)


# Loading -----------------------------------------------------------------------------

@pytest.mark.parametrize("prefix", ["", "module."])
def test_lmdrive_checkpoint_loads_strictly(tmp_path, enc, base, prefix):
    state = {prefix + k: v for k, v in lmdrive_state_dict(enc).items()}
    path = tmp_path / "vision-encoder-r50.pth.tar"
    torch.save({"epoch": 3, "arch": "memfuser_baseline_e1d3", "state_dict": state}, path)
    fresh = VisionEncoder(CFG)
    loaded = load_vision_encoder(fresh, path)
    assert len(loaded) == len(enc.state_dict())
    x, ref = base
    assert torch.equal(run(fresh, x), ref)


@pytest.mark.parametrize("file, key, edit", [
    ("v.pth.tar", "decoder.layers.1.multihead_attn.in_proj_bias", lambda s, k: s.pop(k)),
    ("a.pth.tar", "lidar_backbone.extra.weight", lambda s, k: s.update({k: torch.zeros(1)})),
    ("b.pth.tar", "rgb_patch_embed.backbone.bn1.bias", lambda s, k: s.update({k: s[k] + 1})),
], ids=["missing", "unknown", "diverging duplicate"])
def test_a_missing_unknown_or_diverging_key_is_named(tmp_path, enc, file, key, edit):
    state = lmdrive_state_dict(enc)
    edit(state, key)
    torch.save({"state_dict": state}, tmp_path / file)
    with pytest.raises(CheckpointError, match=re.escape(key)):
        load_vision_encoder(VisionEncoder(CFG), tmp_path / file)


# Forward behaviour -------------------------------------------------------------------

def test_output_shape_and_batchnorm_trains_in_train_mode(base):
    _, out = base
    assert out.shape == (1, VISUAL_TOKENS, D) and torch.isfinite(out).all()
    enc = make_encoder()
    bn = next(m for m in enc.modules() if isinstance(m, torch.nn.BatchNorm2d))
    before = bn.running_mean.clone()
    enc.train()
    x = sensors(seed=2, batch=2)
    run(enc, x)                                  # a train-mode pass updates the statistics
    assert not torch.equal(bn.running_mean, before)
    enc.eval()
    torch.testing.assert_close(run(enc, x), run(enc, x))


def test_batch_rows_are_independent(enc):
    x = sensors(seed=2, batch=2)
    out = run(enc, x)
    for i in range(2):
        row = run(enc, {k: v[i:i + 1] for k, v in x.items()})
        torch.testing.assert_close(out[i:i + 1], row, atol=1e-5, rtol=0)


def test_points_beyond_num_points_do_not_matter(enc, base):
    x, ref = base
    n = int(x["num_points"][0])
    g = torch.Generator().manual_seed(7)
    junk = dict(x, lidar=x["lidar"].clone())
    junk["lidar"][:, n:] = random_lidar(g, 1, MAX_POINTS - n)[:, :MAX_POINTS - n]   # in-grid
    junk["lidar"][:, -1] = float("nan")
    torch.testing.assert_close(run(enc, junk), ref, atol=1e-6, rtol=0)
    fewer = dict(x, num_points=x["num_points"] - 5000)                   # and they do count
    assert (run(enc, fewer) - ref).abs().max() > 1e-3


def test_point_order_does_not_matter(enc, base):
    x, ref = base
    n = int(x["num_points"][0])
    g = torch.Generator().manual_seed(3)
    shuffled = dict(x, lidar=x["lidar"].clone())
    shuffled["lidar"][:, :n] = x["lidar"][:, torch.randperm(n, generator=g)]
    torch.testing.assert_close(run(enc, shuffled), ref, atol=1e-5, rtol=0)


def test_speed_and_every_view_change_the_output(enc, base):
    x, ref = base
    for k in ("front", "left", "right", "rear", "focus", "speed"):
        other = dict(x, **{k: x[k] + 1.0})
        assert (run(enc, other) - ref).abs().max() > 1e-4, k


# Fidelity with LMDrive's own formulations ---------------------------------------------

def lmdrive_pillars(pp, lidar, num_points):
    """LMDrive's PointPillarNet.forward (boolean filter, unique, scatter mean/max, canvas
    assignment), with torch_scatter replaced by torch.scatter_reduce."""
    coords, kept = [], []
    for b, pts in enumerate(lidar):
        pts = pts[:num_points[b]]
        keep = ((pts[:, 0] >= pp.min_x) & (pts[:, 0] < pp.max_x)
                & (pts[:, 1] >= pp.min_y) & (pts[:, 1] < pp.max_y))
        pts = pts[keep]
        c = ((pts[:, [0, 1]] - torch.tensor([pp.min_x, pp.min_y])) * pp.ppm).long()
        coords.append(torch.nn.functional.pad(c, (1, 0), value=b))
        kept.append(pts)
    coords, pts = torch.cat(coords), torch.cat(kept)
    uniq, inv = coords.unique(return_inverse=True, dim=0)
    xyz = pts[:, :3]
    mean = torch.zeros(len(uniq), 3).scatter_reduce(0, inv[:, None].expand(-1, 3), xyz, "mean",
                                                    include_self=False)
    x_c = uniq[inv][:, 2:3].float() / pp.ppm + pp.min_x
    y_c = uniq[inv][:, 1:2].float() / pp.ppm + pp.min_y
    feats = torch.cat([pts, xyz - mean[inv], xyz[:, :1] - x_c, xyz[:, 1:2] - y_c], -1)
    f = pp.point_net.net(feats)
    fmax = torch.zeros(len(uniq), f.shape[1]).scatter_reduce(
        0, inv[:, None].expand_as(f), f, "amax", include_self=False)
    g = pp.grid
    canvas = torch.zeros(len(lidar), f.shape[1], g, g)
    canvas[uniq[:, 0], :, (g - 1 - uniq[:, 1]).clamp(0, g - 1), uniq[:, 2].clamp(0, g - 1)] = fmax
    return canvas


def test_pillars_match_lmdrive_algorithm(enc):
    x = sensors(seed=4, batch=2, n_valid=15000)
    x["num_points"][1] = 9000
    pp = enc.lidar_backbone.point_pillar_net
    with torch.no_grad():
        ours = pp(x["lidar"], pp.pillar_cells(x["lidar"], x["num_points"]))
        ref = lmdrive_pillars(pp, x["lidar"], x["num_points"])
    assert ref.abs().sum() > 0
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)


def test_position_encoding_matches_lmdrive():
    f, h, w = 16, 7, 5
    ones = torch.ones(1, h, w)                 # LMDrive: cumsum of a not-mask, normalise, scale
    y = ones.cumsum(1)
    x = ones.cumsum(2)
    y = y / (y[:, -1:, :] + 1e-6) * 2 * math.pi
    x = x / (x[:, :, -1:] + 1e-6) * 2 * math.pi
    dim_t = torch.arange(f, dtype=torch.float32)
    dim_t = 10000 ** (2 * (dim_t // 2) / f)
    px, py = x[..., None] / dim_t, y[..., None] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), 4).flatten(3)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), 4).flatten(3)
    ref = torch.cat((py, px), 3).permute(0, 3, 1, 2)
    torch.testing.assert_close(PositionEmbeddingSine(f)(h, w), ref, atol=1e-6, rtol=0)


def test_attention_matches_torch_multihead_attention():
    torch.manual_seed(0)
    ours = MultiheadAttention(D, CFG.n_heads)
    ref = torch.nn.MultiheadAttention(D, CFG.n_heads).eval()    # LMDrive: sequence-first
    ref.load_state_dict(ours.state_dict())
    q, k = torch.randn(2, 9, D), torch.randn(2, 13, D)
    v = torch.randn(2, 13, D)
    with torch.no_grad():
        expect = ref(q.transpose(0, 1), k.transpose(0, 1), v.transpose(0, 1))[0].transpose(0, 1)
        torch.testing.assert_close(ours(q, k, v), expect, atol=1e-5, rtol=1e-5)


# ONNX --------------------------------------------------------------------------------

def export_onnx(model, args, path) -> str:
    """torch.onnx.export with the dynamo exporter, the TorchScript one as fallback."""
    names = list(SENSORS)
    try:
        torch.onnx.export(model, args, str(path), input_names=names, output_names=["visual"],
                          opset_version=18, dynamo=True, external_data=False)
        return "dynamo"
    except Exception:   # noqa: BLE001 - any exporter failure: try the legacy path
        torch.onnx.export(model, args, str(path), input_names=names, output_names=["visual"],
                          opset_version=18, dynamo=False)
        return "torchscript"


def test_onnx_export_matches_pytorch(tmp_path, enc, base):
    import onnx
    import onnxruntime as ort

    x, ref = base
    x = with_cells(enc, x)
    args = tuple(x[k] for k in SENSORS)
    path = tmp_path / "vision.onnx"
    exporter = export_onnx(enc, args, path)
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    ops = {n.op_type for n in model.graph.node}
    assert not ops & {"NonZero", "Unique", "Loop", "If"}, ops
    for i in model.graph.input:                               # fixed shapes only
        assert all(d.HasField("dim_value") for d in i.type.tensor_type.shape.dim), i.name
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    out = sess.run(None, {k: x[k].numpy() for k in SENSORS})[0]
    print(f"exporter: {exporter}; max |onnx - torch| = {np.abs(out - ref.numpy()).max():.2e}")
    np.testing.assert_allclose(out, ref.numpy(), atol=1e-4, rtol=0)
    # lidar_cells is a real input, not a constant folded in at export
    fewer = {k: x[k].numpy() for k in SENSORS}
    fewer["lidar_cells"] = with_cells(enc, dict(x, num_points=x["num_points"] - 5000))["lidar_cells"].numpy()
    np.testing.assert_allclose(sess.run(None, fewer)[0],
                               run(enc, dict(x, num_points=x["num_points"] - 5000)).numpy(),
                               atol=1e-4, rtol=0)


# smol ----------------------------------------------------------------------------------

@pytest.mark.slow
def test_smol_encoder_size_and_forward():
    """MODEL_SPEC: about 31 M parameters (derived). ResNet-50d trunk 23.53 M, proj 0.52 M,
    LiDAR 1.13 M, encoder 1.32 M, decoder 4.74 M."""
    torch.manual_seed(0)
    enc = VisionEncoder(SMOL_LMDRIVE.vision)
    n = sum(p.numel() for p in enc.parameters())
    print(f"smol vision encoder parameters: {n:,}")
    assert 30.5e6 < n < 32.0e6
    out = run(enc, sensors(seed=5, n_valid=30000))
    assert out.shape == (1, VISUAL_TOKENS, SMOL_LMDRIVE.vision.d_model) and torch.isfinite(out).all()
