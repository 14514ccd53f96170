"""`dsdrive-edge serve`: the runtime as a policy of alpasim's egodriver contract over gRPC,
through carla-driver-interface (the optional extra `dsdrive-edge[serve]`). No torch.

Each session gets its own loop (runtime.loop.Loop: its KV caches and history) over the
shared stage backend, and each `drive` request runs exactly one tick of it on that
request's sensors: planning, the control, then reasoning in the slack of the profile's
period; the answer is the tick's planned waypoints as a trajectory in the rig frame
(alpasim's: x forward, y left, z up, origin on the ground below the rear axle).

Sensors come from the contract (SessionMap):
- each of the model's views takes the declared camera whose optical axis is nearest in yaw
  (front 0, left +60, right -60, rear 180 deg; within 35 deg), resampled through both
  pinhole models onto the model's camera (1200 x 900 or 400 x 300, 100 deg FoV); a view
  without a camera gets a grey image; the session's first line says which;
- a LiDAR sweep (rig frame) is moved to the model's LiDAR frame (x left, y forward, z up
  from the sensor 2.5 m above the ground at the car's centre, RIG_TO_CENTRE_M ahead of the
  rig's origin); none: an empty sweep;
- speed from the ego's dynamic state; the instruction from the configuration (--instruction).
Bad input (an image of the wrong size or encoding, a step at or before the last, a NaN
pose or speed) is an error for that request alone; the session and every other session
go on. A session past the memory budget's count is refused at start.
"""
from __future__ import annotations

import contextlib
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from edge.sensors import CAMERA_SHAPES, Frame

INSTALL = "pip install 'dsdrive-edge[serve]'"
RIG_TO_CENTRE_M = 1.4        # the car's centre ahead of the rig's origin (rear axle), m
LIDAR_HEIGHT_M = 2.5         # the model's LiDAR above the ground (MODEL_SPEC 2)
MODEL_FOV_DEG = 100.0
VIEW_YAW_DEG = {"front": 0.0, "left": 60.0, "right": -60.0, "rear": 180.0}
MAX_YAW_GAP_DEG = 35.0
GREY = 128
WAYPOINT_STEP_US = 500_000   # 0.5 s between waypoints (MODEL_SPEC 1)


class ServeError(ValueError):
    """A request or session the server refuses (the gRPC error's message, one line)."""


def available() -> bool:
    try:
        import carla_driver_interface  # noqa: F401
    except Exception:
        return False
    return True


@dataclass
class CameraMap:
    """One model view sampled from one declared camera: out[r, c] = img[ys, xs] where
    `inside`, else grey (nearest pixel; the maps are computed once a session)."""
    logical_id: str
    width: int
    height: int
    ys: np.ndarray
    xs: np.ndarray
    inside: np.ndarray
    coverage: float                 # share of the model view the camera covers

    def apply(self, img: np.ndarray, out: np.ndarray) -> None:
        if img.shape != (self.height, self.width, 3):
            raise ServeError(f"camera {self.logical_id!r}: image is {img.shape[1]} x "
                             f"{img.shape[0]}, the session declared {self.width} x {self.height}")
        out[:] = GREY
        out[self.inside] = img[self.ys[self.inside], self.xs[self.inside]]


def _yaw_deg(rot: np.ndarray) -> float:
    """Yaw of a camera body's x axis (rig frame, counter-clockwise), degrees."""
    return math.degrees(math.atan2(rot[1, 0], rot[0, 0]))


def camera_map(camera, view: str) -> CameraMap:
    """The sampling of a declared camera (an AvailableCamera of the contract, optical
    frame in the rig) onto the model's `view`."""
    from carla_driver_interface.geometry import Pose, optical_to_body
    body = optical_to_body(Pose.from_proto(camera.rig_to_camera))
    r_cam = body.rotation_matrix                               # rig <- camera body
    intr = camera.intrinsics
    w, h = int(intr.resolution_w), int(intr.resolution_h)
    p = intr.opencv_pinhole_param
    fx, fy, cx, cy = p.focal_length_x, p.focal_length_y, p.principal_point_x, p.principal_point_y
    if not all(math.isfinite(v) and v > 0 for v in (fx, fy, w, h)):
        raise ServeError(f"camera {camera.logical_id!r}: intrinsics must be finite and positive")
    mh, mw = CAMERA_SHAPES[view][:2]
    f = (mw / 2) / math.tan(math.radians(MODEL_FOV_DEG / 2))
    yaw = math.radians(VIEW_YAW_DEG[view])
    u = (np.arange(mw) + 0.5 - mw / 2) / f
    v = (np.arange(mh) + 0.5 - mh / 2) / f
    uu, vv = np.meshgrid(u, v)
    # model camera body rays (x forward, y left, z up), then into the rig and the camera
    c, s = math.cos(yaw), math.sin(yaw)
    rays = np.stack([np.ones_like(uu), -uu, -vv], -1)
    rays = rays @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    local = rays @ r_cam                                       # camera body <- rig
    fwd = local[..., 0]
    ok = fwd > 1e-6
    x = cx + fx * (-local[..., 1]) / np.where(ok, fwd, 1.0)
    y = cy + fy * (-local[..., 2]) / np.where(ok, fwd, 1.0)
    inside = ok & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    xs = np.clip(x, 0, w - 1).astype(np.int32)
    ys = np.clip(y, 0, h - 1).astype(np.int32)
    return CameraMap(camera.logical_id, w, h, ys, xs, inside, float(inside.mean()))


@dataclass
class SessionMap:
    """What the model gets from a session's declared sensors, and what it lacks."""
    views: dict[str, CameraMap | None]
    notes: list[str] = field(default_factory=list)

    @staticmethod
    def from_cameras(cameras: dict) -> "SessionMap":
        from carla_driver_interface.geometry import Pose, optical_to_body
        yaws = {cid: _yaw_deg(optical_to_body(Pose.from_proto(cam.rig_to_camera)).rotation_matrix)
                for cid, cam in cameras.items()}
        views, notes = {}, []
        for view, want in VIEW_YAW_DEG.items():
            gap = lambda cid: abs((yaws[cid] - want + 180) % 360 - 180)
            best = min(yaws, key=gap) if yaws else None
            if best is None or gap(best) > MAX_YAW_GAP_DEG:
                views[view] = None
                notes.append(f"{view} view: no camera within {MAX_YAW_GAP_DEG:g} deg of "
                             f"{want:g} deg yaw, grey")
                continue
            views[view] = camera_map(cameras[best], view)
            if views[view].coverage < 0.999:
                notes.append(f"{view} view from {best!r} covers {views[view].coverage:.0%} "
                             f"of the model's 100 deg view (the rest grey)")
        return SessionMap(views, notes)


def lidar_to_model(points_rig: np.ndarray) -> np.ndarray:
    """LiDAR points [N, 4] in the rig frame -> the model's raw LiDAR frame [N, 4]:
    x left, y forward of the car's centre, z up from the sensor (LIDAR_HEIGHT_M)."""
    p = np.asarray(points_rig, np.float32)
    return p[:, [1, 0, 2, 3]] - np.array([0.0, RIG_TO_CENTRE_M, LIDAR_HEIGHT_M, 0.0], np.float32)


def rig_trajectory(waypoints: np.ndarray, time_now_us: int):
    """The plan's waypoints [5, 2] (model frame: +x right, forward -y, of the car's centre)
    -> a carla_driver_interface Trajectory of the rig's origin in the rig frame, from
    time_now_us every 0.5 s: the centre's path in the rig frame, each point moved back
    RIG_TO_CENTRE_M along the path's heading there."""
    from carla_driver_interface.geometry import Pose, Trajectory
    wp = np.asarray(waypoints, np.float64)
    centre = np.concatenate([[[RIG_TO_CENTRE_M, 0.0]],
                             np.stack([RIG_TO_CENTRE_M - wp[:, 1], -wp[:, 0]], 1)])   # [6, 2]
    poses, stamps = [Pose.from_xyz_yaw(0.0, 0.0, 0.0, 0.0)], [int(time_now_us)]
    for k in range(1, len(centre)):
        d = centre[min(k + 1, len(centre) - 1)] - centre[k - 1]
        yaw = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-3 else 0.0
        x, y = centre[k] - RIG_TO_CENTRE_M * np.array([math.cos(yaw), math.sin(yaw)])
        poses.append(Pose.from_xyz_yaw(float(x), float(y), 0.0, yaw))
        stamps.append(int(time_now_us + k * WAYPOINT_STEP_US))
    return Trajectory(stamps, poses)


class _Pending:
    """The loop's source: the frame of the request being served, once."""

    def __init__(self):
        self.frame: Frame | None = None

    def __iter__(self):
        return self

    def __next__(self) -> Frame:
        if self.frame is None:
            raise StopIteration
        f, self.frame = self.frame, None
        return f


class SessionLoop:
    """One session's loop over the shared stages: one tick a drive request."""

    def __init__(self, session, sensors: SessionMap, build, instruction: str):
        self.session, self.sensors, self.instruction = session, sensors, instruction
        self.source = _Pending()
        self.loop = build(self.source)
        self.started = False
        self.last_us: int | None = None
        self.last_plan: np.ndarray | None = None
        self.records = 0
        self.images = {cam: np.full(shape, GREY, np.uint8) for cam, shape in CAMERA_SHAPES.items()}
        self.lock = threading.Lock()        # one request of a session at a time

    def frame(self, ctx) -> Frame:
        """The request's sensors as a Frame (ServeError on bad input)."""
        s = self.session
        for view, cmap in self.sensors.views.items():
            if cmap is None:
                continue
            latest = s.latest_frame(cmap.logical_id)
            if latest is None:
                continue                         # no image yet: the last (or grey) stays
            try:
                img = latest.as_array()
            except Exception as e:               # not a PNG / JPEG, truncated
                raise ServeError(f"camera {cmap.logical_id!r}: cannot decode its image "
                                 f"({type(e).__name__})") from None
            cmap.apply(img, self.images[view])
        lidar = np.zeros((0, 4), np.float32)
        for frames in s.frame_history.values():
            if frames and hasattr(frames[-1], "points_xyzi"):
                pts = frames[-1].as_array()
                lidar = lidar_to_model(pts[np.isfinite(pts[:, :3]).all(1)])
        speed = s.speed_mps()
        pose = s.latest_pose()
        if not math.isfinite(speed) or (pose is not None and not (
                np.isfinite(pose.position).all() and np.isfinite(pose.quat_xyzw).all())):
            raise ServeError("the ego's pose or speed is not finite")
        return Frame(front=self.images["front"], left=self.images["left"],
                     right=self.images["right"], rear=self.images["rear"], lidar=lidar,
                     speed=float(min(max(speed, 0.0), 99.0)), instruction=self.instruction,
                     notice=None, timestamp=ctx.time_now_us / 1e6)

    def drive(self, ctx) -> tuple[np.ndarray | None, dict]:
        """One tick on the request's sensors: (waypoints [5, 2] or None, debug scalars)."""
        with self.lock:
            now = int(ctx.time_now_us)
            if self.last_us is not None and now <= self.last_us:
                raise ServeError(f"step at {now} us is not after the last one ({self.last_us} "
                                 f"us): out of order or repeated")
            self.source.frame = self.frame(ctx)
            if not self.started:                 # warm-up, and the budget with this session
                from runtime.memory import MemoryBudgetError
                try:
                    self.loop.start(check_memory=True)
                except MemoryBudgetError as e:
                    raise ServeError(str(e)) from None
                self.started = True
            rec = self.loop.tick_now()
            self.last_us = now
            self.records += 1
            held = rec is None or rec.waypoints is None
            if not held:
                self.last_plan = np.array(rec.waypoints, np.float32)
            scalars = {"planning_ms": float(rec.planning_ms) if rec else 0.0,
                       "missed": float(bool(rec and rec.missed)), "held": float(held),
                       "p_end": float(rec.p_end) if rec and rec.p_end is not None else -1.0}
            return self.last_plan, scalars

    def close(self) -> dict:
        self.loop.close()
        return self.loop.summary.to_dict()


def make_driver(bundle, profile, stages, tokenizer, instruction: str, max_sessions: int,
                log=None, say=print):
    """The BaseDriver of carla-driver-interface that serves the bundle (imported here:
    the extra is optional)."""
    from carla_driver_interface.driver import BaseDriver, DriveResult
    from carla_driver_interface.geometry import Trajectory
    from runtime.loop import LoopOptions, build_loop

    class EdgeDriver(BaseDriver):
        name = "dsdrive-edge"
        frame_history_length = 1

        def __init__(self):
            self.sessions: dict[str, SessionLoop] = {}
            self.lock = threading.Lock()
            self.summaries: dict[str, dict] = {}

        def on_session_start(self, session) -> None:
            with self.lock:
                if len(self.sessions) >= max_sessions:
                    raise ServeError(f"{len(self.sessions)} sessions are open, the most the "
                                     f"memory budget ({profile.loop.memory_budget_mb:g} MB) allows")
                sensors = SessionMap.from_cameras(session.cameras)
                build = lambda src: build_loop(bundle, profile, stages, src, tokenizer,
                                               LoopOptions(sleep=lambda s: None))
                self.sessions[session.uuid] = SessionLoop(session, sensors, build, instruction)
            say(f"session {session.uuid}: cameras {sorted(session.cameras)}; "
                + ("; ".join(sensors.notes) or "every view has its camera")
                + f"; LiDAR from the requests' sweeps when sent, else none; instruction "
                  f"{instruction!r}")

        def on_session_close(self, session) -> None:
            with self.lock:
                sl = self.sessions.pop(session.uuid, None)
            if sl is not None:
                self.summaries[session.uuid] = sl.close()
                say(f"session {session.uuid} closed after {sl.records} steps")

        def drive(self, ctx):
            sl = self.sessions.get(ctx.session.uuid)
            if sl is None:
                raise ServeError(f"session {ctx.session.uuid} is not open")
            t0 = time.perf_counter()
            waypoints, scalars = sl.drive(ctx)
            scalars["serve_ms"] = (time.perf_counter() - t0) * 1e3
            traj = (rig_trajectory(waypoints, ctx.time_now_us) if waypoints is not None
                    else Trajectory.empty())
            if log is not None:
                log({"session": ctx.session.uuid, "time_now_us": int(ctx.time_now_us),
                     **scalars})
            return DriveResult(trajectory_in_rig=traj, debug_scalars=scalars)

    return EdgeDriver()


def sessions_in_budget(prepared) -> int:
    """How many sessions the profile's memory budget leaves room for beside the stages
    loaded now: each holds its own KV caches and buffers (~what Loop.memory_need counts
    besides the shared weights and token table)."""
    from runtime.driver import cache_shape
    from runtime.memory import rss_mb
    cfg = prepared.bundle.config
    per = sum(2 * 4 * int(np.prod(cache_shape(cfg, st))) for st in ("backbone", "reason"))
    per_mb = per / 2**20 + 8.0                  # + frames, preprocessing and loop buffers
    free = prepared.profile.loop.memory_budget_mb - rss_mb()
    return max(1, int(free // per_mb))


def start(driver, host: str, port: int, workers: int = 8):
    """(a started gRPC server of the egodriver contract for driver, with the standard
    health service, its bound port). RuntimeError when it cannot bind."""
    from carla_driver_interface.server import build_server
    server, bound = build_server(driver, port=port, host=host, max_workers=workers)
    with contextlib.suppress(ImportError):      # without it the contract's get_version answers
        from grpc_health.v1 import health, health_pb2, health_pb2_grpc
        status = health.HealthServicer()
        status.set("", health_pb2.HealthCheckResponse.SERVING)
        health_pb2_grpc.add_HealthServicer_to_server(status, server)
    server.start()
    return server, bound
