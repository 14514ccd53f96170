"""`dsdrive-edge serve` (runtime/serve.py) over real gRPC on loopback: FakeLoop of
carla-driver-interface drives a tiny bundle through the egodriver contract, and hostile
requests each get a gRPC error with a clear message while the server keeps serving.
Every loop is bounded in steps and seconds; all traffic stays on 127.0.0.1."""
from __future__ import annotations

import io
import uuid

import numpy as np
import pytest

cdi = pytest.importorskip("carla_driver_interface")
grpc = pytest.importorskip("grpc")

from carla_driver_interface.contract import contract_metadata, negotiate  # noqa: E402
from carla_driver_interface.geometry import Pose, Trajectory  # noqa: E402
from carla_driver_interface.protocol import (DriveRequest, DriveSessionCloseRequest,  # noqa: E402
                                             DriveSessionRequest, DynamicState,
                                             EgodriverServiceStub, RolloutCameraImage,
                                             RolloutEgoTrajectory, Vec3, channel_options)
from carla_driver_interface.testing import FakeCamera, FakeLoop  # noqa: E402

TIMEOUT_S = 60.0
# the model's rig as FakeLoop cameras: front 100 deg, and the three 400 x 300 views
CAMERAS = (FakeCamera("front", 1200, 900, 100.0, x=2.7, z=2.3),
           FakeCamera("left", 400, 300, 100.0, x=2.7, z=2.3, yaw_left_deg=60.0),
           FakeCamera("right", 400, 300, 100.0, x=2.7, z=2.3, yaw_left_deg=-60.0),
           FakeCamera("rear", 400, 300, 100.0, x=0.1, z=2.3, yaw_left_deg=180.0))


@pytest.fixture(scope="module")
def server(tiny_fp32_bundle):
    from runtime.prepare import prepare
    from world.source import open_source
    from runtime import serve
    p = prepare("cpu-2core", str(tiny_fp32_bundle), "synthetic:0", open_source)
    lines = []
    driver = serve.make_driver(p.bundle, p.profile, p.stages, p.tokenizer, "Follow the lane.",
                               2, None, lines.append)
    srv, port = serve.start(driver, "127.0.0.1", 0)
    yield f"127.0.0.1:{port}", driver, lines
    srv.stop(grace=5.0).wait()


def test_fakeloop_drives_the_bundle_every_step_answered(server):
    target, driver, lines = server
    with FakeLoop(target, CAMERAS, step_s=0.2, initial_speed_mps=5.0, timeout_s=TIMEOUT_S) as loop:
        result = loop.run(steps=12)
    assert result.steps == 12 and not result.terminated_by_policy
    # the policy's debug payload (CarlaDriveDebugInfo): the tick's scalars, "held" 0 or 1
    assert all(d is not None and d.scalars.get("held", -1.0) in (0.0, 1.0) for d in result.debug)
    assert np.isfinite(result.ego.positions).all()
    assert any("cameras" in ln and "every view has its camera" in ln for ln in lines), lines


def test_a_session_with_one_narrow_camera_says_what_the_model_gets(server):
    target, driver, lines = server
    with FakeLoop(target, (FakeCamera(),), step_s=0.2, timeout_s=TIMEOUT_S) as loop:
        loop.run(steps=3)
    said = [ln for ln in lines if "covers" in ln or "grey" in ln]
    assert any("left view: no camera" in ln for ln in said)
    assert any("front view from 'camera_front' covers" in ln for ln in said)


def test_the_plan_is_a_rig_frame_trajectory_every_half_second():
    from runtime.serve import RIG_TO_CENTRE_M, rig_trajectory
    wp = np.stack([np.zeros(5), -np.arange(1, 6) * 2.0], 1)      # straight ahead, 4 m/s
    traj = rig_trajectory(wp, 1_000_000)
    assert len(traj) == 6 and traj.timestamps_us == [1_000_000 + 500_000 * k for k in range(6)]
    np.testing.assert_allclose(traj.positions[1:, 0], np.arange(1, 6) * 2.0, atol=1e-9)
    np.testing.assert_allclose(traj.positions[:, 1], 0.0, atol=1e-9)
    left = rig_trajectory(np.stack([-np.ones(5), -np.arange(1, 6) * 2.0], 1), 0)
    assert (left.positions[1:, 1] > 0).all()                      # model -x is the rig's +y
    assert RIG_TO_CENTRE_M > 0


def test_lidar_moves_from_the_rig_to_the_model_frame():
    from runtime.serve import LIDAR_HEIGHT_M, RIG_TO_CENTRE_M, lidar_to_model
    pts = np.array([[10.0, 2.0, 0.0, 0.5]], np.float32)          # 10 m ahead, 2 m left, ground
    got = lidar_to_model(pts)[0]
    np.testing.assert_allclose(got, [2.0, 10.0 - RIG_TO_CENTRE_M, -LIDAR_HEIGHT_M, 0.5])


class Client:
    """Raw requests of the contract, for the hostile cases."""

    def __init__(self, target):
        self.channel = grpc.insecure_channel(target, options=channel_options())
        self.stub = EgodriverServiceStub(self.channel)
        _, self.revision = negotiate(self.stub, timeout=TIMEOUT_S)

    def start(self, sid=None, cameras=CAMERAS[:1]):
        sid = sid or str(uuid.uuid4())
        req = DriveSessionRequest(session_uuid=sid, random_seed=0)
        req.rollout_spec.vehicle.available_cameras.extend(c.available_camera(self.revision)
                                                          for c in cameras)
        self.stub.start_session(req, timeout=TIMEOUT_S, metadata=contract_metadata(self.revision))
        return sid

    def observe(self, sid, now_us, image=None, x=0.0, speed=3.0, camera=CAMERAS[0]):
        ego = RolloutEgoTrajectory(session_uuid=sid)
        ego.trajectory.CopyFrom(Trajectory([now_us], [Pose.from_xyz_yaw(x, 0.0, 0.0, 0.0)]).to_proto())
        ego.dynamic_states.append(DynamicState(linear_velocity=Vec3(x=speed, y=0.0, z=0.0)))
        self.stub.submit_egomotion_observation(ego, timeout=TIMEOUT_S)
        msg = RolloutCameraImage(session_uuid=sid)
        msg.camera_image.logical_id = camera.logical_id
        msg.camera_image.frame_start_us = msg.camera_image.frame_end_us = now_us
        msg.camera_image.image_bytes = image if image is not None else _jpeg(camera.height, camera.width)
        self.stub.submit_image_observation(msg, timeout=TIMEOUT_S)

    def drive(self, sid, now_us):
        return self.stub.drive(DriveRequest(session_uuid=sid, time_now_us=now_us,
                                            time_query_us=now_us + 200_000), timeout=TIMEOUT_S)

    def close(self, sid):
        self.stub.close_session(DriveSessionCloseRequest(session_uuid=sid), timeout=TIMEOUT_S)


def _jpeg(h, w):
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.full((h, w, 3), 90, np.uint8)).save(buf, format="JPEG")
    return buf.getvalue()


def _fails(fn, code=None) -> str:
    with pytest.raises(grpc.RpcError) as e:
        fn()
    if code is not None:
        assert e.value.code() == code, (e.value.code(), e.value.details())
    details = e.value.details() or ""
    assert details and "\n" not in details.strip(), details
    return details


def test_hostile_requests_each_get_a_clear_grpc_error_and_others_go_on(server):
    target, driver, _ = server
    c = Client(target)
    good = c.start()
    c.observe(good, 0)
    assert len(Trajectory.from_proto(c.drive(good, 0).trajectory)) == 6
    errors = []
    errors.append(_fails(lambda: c.drive("no-such-session", 0), grpc.StatusCode.NOT_FOUND))
    errors.append(_fails(lambda: c.start(good), grpc.StatusCode.ALREADY_EXISTS))
    c.observe(good, 300_000)
    assert len(Trajectory.from_proto(c.drive(good, 300_000).trajectory)) == 6
    errors.append(_fails(lambda: c.drive(good, 300_000)))                      # repeated step
    errors.append(_fails(lambda: c.drive(good, 0)))                            # out of order
    # each bad observation is refused where it arrives or at the drive that would use it
    bad = ((500_000, {"image": b"not an image at all"}), (700_000, {"image": _jpeg(100, 100)}),
           (900_000, {"x": float("nan")}), (1_100_000, {"speed": float("inf")}))
    for now, kw in bad:
        errors.append(_fails(lambda now=now, kw=kw: (c.observe(good, now, **kw), c.drive(good, now))))
        c.observe(good, now + 100_000)                  # a good observation puts it right
    second = c.start()
    errors.append(_fails(lambda: c.start(), grpc.StatusCode.FAILED_PRECONDITION))   # over 2
    c.close(second)
    errors.append(_fails(lambda: c.drive(second, 0), grpc.StatusCode.NOT_FOUND))    # closed
    for k in range(10):                                                         # 10 more unknown ids
        errors.append(_fails(lambda k=k: c.drive(f"bogus-{k}", k), grpc.StatusCode.NOT_FOUND))
    assert len(errors) >= 20
    words = " ".join(errors)
    for w in ("not after the last", "decode", "declared", "not finite", "sessions are open"):
        assert w in words, w
    c.observe(good, 1_400_000)                                                  # still serving
    assert len(Trajectory.from_proto(c.drive(good, 1_400_000).trajectory)) == 6
    c.close(good)
