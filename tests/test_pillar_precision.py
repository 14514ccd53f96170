"""The LiDAR pillar stage under every backend precision (issue "a fresh machine runs the
demo": at bf16 the pillar scatter's index arithmetic broke, cell indices up to 57599 do not
survive bf16 rounding).

- The host computes each point's pillar cell (edge.sensors.lidar_cells, compiled) exactly
  as the reference does (PointPillarNet.pillar_cells), on hostile point sets.
- Structural, on every host: in the encoder graph that quantize builds for OpenVINO, no
  floating-point value lies on the path into a scatter's or gather's indices.
- The pillar stage alone (lidar, lidar_cells -> canvas) on onnxruntime, on OpenVINO at f32
  and, where the CPU has BF16, at bf16, against PyTorch: the same pillars filled, and f32
  within 1e-5 of the output scale, bf16 within 0.1. bf16 rounds the points' coordinates
  (7.1 m to 1/32 m) before the PointNet's layers: measured on an AVX-512 BF16 EPYC,
  OpenVINO at bf16 came 0.024-0.063 of the scale from fp32 PyTorch, PyTorch's own bf16
  0.0075-0.013. A broken scatter puts a pillar's features in another cell: an error of the
  whole scale, and a mask that differs.
"""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from edge.config import MAX_POINTS, TINY
from edge.model.pointpillars import PointPillarNet
from edge.sensors import lidar_cells, lidar_cells_reference

VISION = TINY.vision
F32_TOL, BF16_TOL = 1e-5, 1e-1      # x the output's max |value|


def cpu_has_bf16() -> bool:
    """lscpu's avx512_bf16 or amx_bf16 flag (read from /proc/cpuinfo)."""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return any(f in text.split() for f in ("avx512_bf16", "amx_bf16"))


def point_sets() -> dict[str, tuple[np.ndarray, int]]:
    """name -> (lidar f32 [MAX_POINTS, 4] as preprocessing leaves it, num_points)."""
    (x0, x1), (y0, y1) = VISION.x_range, VISION.y_range
    rng = np.random.default_rng(0)
    out = {}
    empty = np.zeros((MAX_POINTS, 4), np.float32)
    out["no points"] = (empty, 0)
    one = empty.copy()
    one[0] = [3.3, -7.1, 0.5, 0.9]
    out["one point"] = (one, 1)
    eps = np.float32(1e-3)
    corners = empty.copy()
    corners[:8, :2] = [[x0, y0], [x0, y1 - eps], [x1 - eps, y0], [x1 - eps, y1 - eps],
                       [x1, y1], [x0 - eps, y0], [np.nextafter(np.float32(x1), np.float32(0)), 0],
                       [0, np.nextafter(np.float32(y1), np.float32(0))]]
    corners[:8, 2:] = 1.0
    out["far corners and edges"] = (corners, 8)
    # every point in one of 16 pillars: far more points than pillars, many per pillar
    crowd = empty.copy()
    cell = rng.integers(0, 4, (MAX_POINTS, 2)).astype(np.float32)
    crowd[:, :2] = cell * 0.25 + rng.uniform(0, 0.24, (MAX_POINTS, 2)).astype(np.float32)
    crowd[:, 2:] = rng.uniform(-2, 2, (MAX_POINTS, 2))
    out["more points than pillars"] = (crowd, MAX_POINTS)
    spread = empty.copy()
    spread[:, 0] = rng.uniform(x0 - 5, x1 + 5, MAX_POINTS)
    spread[:, 1] = rng.uniform(y0 - 5, y1 + 5, MAX_POINTS)
    spread[:, 2:] = rng.uniform(-2, 2, (MAX_POINTS, 2))
    out["a full sweep, some off the grid"] = (spread, 30000)
    return out


CASES = point_sets()


@pytest.mark.parametrize("case", list(CASES))
def test_host_cells_equal_the_reference(case):
    lidar, n = CASES[case]
    torch.manual_seed(0)
    pp = PointPillarNet(VISION)
    want = pp.pillar_cells(torch.from_numpy(lidar)[None], torch.tensor([n]))[0].numpy()
    got = lidar_cells(lidar, n, VISION)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(lidar_cells_reference(lidar, n, VISION), want)
    g = VISION.grid_size
    assert ((got == -1) | ((got >= 0) & (got < g * g))).all()
    assert (got[n:] == -1).all()


@pytest.fixture(scope="module")
def pillar_graph(tmp_path_factory):
    """PointPillarNet alone (trained-looking BatchNorm), exported to ONNX: (net, path)."""
    from edge.contract import StageSpec, TensorSpec
    from quantize.export import export_graph, save_model
    torch.manual_seed(0)
    net = PointPillarNet(VISION).eval()
    with torch.no_grad():
        for name, b in net.named_buffers():
            if name.endswith("running_mean"):
                b.normal_(0, 0.1)
            elif name.endswith("running_var"):
                b.uniform_(0.5, 1.5)
    g = VISION.grid_size
    spec = StageSpec("pillars", (TensorSpec("lidar", "float32", (1, MAX_POINTS, 4)),
                                 TensorSpec("lidar_cells", "int64", (1, MAX_POINTS))),
                     (TensorSpec("canvas", "float32", (1, VISION.pillar_features, g, g)),), {})
    lidar, n = CASES["a full sweep, some off the grid"]
    feeds = {"lidar": lidar[None], "lidar_cells": lidar_cells(lidar, n, VISION)[None]}
    path = tmp_path_factory.mktemp("pillars") / "pillars.onnx"
    save_model(export_graph(_Named(net), spec, feeds, "dynamo"), path)
    return net, path


class _Named(torch.nn.Module):
    """The net with its inputs named as the stage table names them (torch.export)."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, lidar, lidar_cells):
        return self.net(lidar, lidar_cells)


def _torch(net, feeds):
    with torch.no_grad():
        return net(torch.from_numpy(feeds["lidar"]), torch.from_numpy(feeds["lidar_cells"])).numpy()


def _feeds(case):
    lidar, n = CASES[case]
    return {"lidar": lidar[None].copy(), "lidar_cells": lidar_cells(lidar, n, VISION)[None]}


def test_the_pillar_graph_has_no_float_index_path(pillar_graph):
    from quantize.target import float_index_path
    _, path = pillar_graph
    assert float_index_path(onnx.load(str(path))) is None


def test_a_float_index_path_is_found():
    """The check itself: a graph that floors a float into a scatter's indices is caught."""
    from onnx import TensorProto, helper
    from quantize.target import float_index_path
    nodes = [helper.make_node("Floor", ["x"], ["f"]),
             helper.make_node("Cast", ["f"], ["i"], to=TensorProto.INT64),
             helper.make_node("ScatterElements", ["data", "i", "u"], ["y"], axis=0)]
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4]),
                     helper.make_tensor_value_info("data", TensorProto.FLOAT, [8]),
                     helper.make_tensor_value_info("u", TensorProto.FLOAT, [4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [8])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    why = float_index_path(model)
    assert why is not None and "ScatterElements" in why and "Floor" in why


@pytest.mark.parametrize("case", list(CASES))
def test_pillars_on_onnxruntime_match_pytorch(pillar_graph, case):
    import onnxruntime as ort
    net, path = pillar_graph
    feeds = _feeds(case)
    want = _torch(net, feeds)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, feeds)[0]
    scale = max(float(np.abs(want).max()), 1.0)
    assert np.abs(got - want).max() <= F32_TOL * scale


@pytest.mark.parametrize("precision", ["f32", "bf16"])
@pytest.mark.parametrize("case", list(CASES))
def test_pillars_on_openvino_match_pytorch(pillar_graph, case, precision):
    pytest.importorskip("openvino", reason="OpenVINO is not installed")
    from runtime.ov_backend import OvRunner, bf16_supported
    if precision == "bf16" and not (cpu_has_bf16() or bf16_supported()):
        pytest.skip("this CPU has no BF16 (lscpu shows neither avx512_bf16 nor amx_bf16): "
                    "OpenVINO would compute f32, which the f32 case covers")
    net, path = pillar_graph
    feeds = _feeds(case)
    want = _torch(net, feeds)
    run = OvRunner(path, ["lidar", "lidar_cells"], ["canvas"], 2,
                   {"INFERENCE_PRECISION_HINT": precision})
    got = run.run(feeds)["canvas"]
    scale = max(float(np.abs(want).max()), 1.0)
    tol = F32_TOL if precision == "f32" else BF16_TOL
    assert np.abs(got - want).max() <= tol * scale, f"{case} at {precision}"
    assert ((got != 0) == (want != 0)).mean() > 0.999          # the same pillars filled


def test_the_encoders_openvino_candidate_has_no_float_index_path(tmp_path):
    """The encoder graph quantize builds for OpenVINO (at bf16 on a BF16 CPU): integer
    cells all the way into the pillar scatters, on whatever host builds it."""
    from quantize.target import float_index_path, openvino_candidate
    from tests.tiny_stages import tiny_stages
    from quantize.export import export_graph, save_model
    st = tiny_stages()                               # the export before fusion, as quantize's
    save_model(export_graph(st.modules["encoder"], st.specs["encoder"], st.feeds["encoder"],
                            "dynamo"), tmp_path / "fp32.onnx")
    cand = openvino_candidate("encoder", "int8", tmp_path / "fp32.onnx", tmp_path / "encoder.onnx")
    model = onnx.load(str(cand.path))
    scatters = [n for n in model.graph.node if n.op_type == "ScatterElements"]
    assert len(scatters) >= 2                        # the pillar mean and the pillar max
    assert float_index_path(model) is None
    assert "f32_because" not in cand.settings
