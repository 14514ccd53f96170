"""Frames from the synthetic world, and `open_source` for the command line. No torch.

`SyntheticSource(seed)` drives world.scenario.World with its expert and renders every
frame as the car's sensors would (world.render, world.lidar): frame i depends only on
(seed, i). Notices come from what happens in the world (a light ahead turning yellow,
the car ahead braking hard), on the frame it happens.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import replace

import numpy as np

from edge.sensors import Frame
from world.lidar import sweep
from world.render import Renderer
from world.replay import ReplaySource, SourceError
from world.scenario import INSTRUCTIONS, World
from world.scene import Scene, snapshot, truth_of
from world.truth import DriveTruth, waypoints_from_poses

DEFAULT_INSTRUCTIONS: tuple[str, ...] = tuple(t for texts in INSTRUCTIONS.values() for t in texts)
NOTICES = {"light": "The traffic light ahead is turning red.",
           "brake": "The car ahead is braking."}
DEFAULT_NOTICES: tuple[str, ...] = tuple(NOTICES.values())
_KEEP = 64                    # recent snapshots kept for frame_at (older ones: re-simulated)
_RENDERER: Renderer | None = None


def renderer() -> Renderer:
    """One Renderer per process (its per-pixel rays are ~20 MB)."""
    global _RENDERER
    if _RENDERER is None:
        _RENDERER = Renderer()
    return _RENDERER


class SyntheticSource:
    """A deterministic drive of the synthetic world with its truth: frame i depends only on
    (seed, i). Each frame carries `truth` (world.truth.DriveTruth).

    With `instructions` (and `instruction_every`, default 300) given, the instruction text
    instead cycles through them every `instruction_every` frames and `truth.end` is False:
    the drive's manoeuvres then do not follow the text (for tests of history resets).
    """

    def __init__(self, seed: int = 0, tick_hz: float = 10.0,
                 instructions: tuple[str, ...] | None = None,
                 instruction_every: int | None = None):
        if not tick_hz > 0:
            raise ValueError(f"tick_hz must be > 0, got {tick_hz}")
        if instruction_every is not None and instruction_every < 1:
            raise ValueError(f"instruction_every must be >= 1, got {instruction_every}")
        if instruction_every is not None and instructions is None:
            instructions = DEFAULT_INSTRUCTIONS
        if instructions is not None and not instructions:
            raise ValueError("instructions must not be empty")
        self.seed = int(seed)
        self.tick_hz = float(tick_hz)
        self.instructions = None if instructions is None else tuple(instructions)
        self.instruction_every = int(instruction_every or 300)
        self.index = 0                                   # next frame next_frame() returns
        self._reset()

    def _reset(self) -> None:
        self.world = World(self.seed, self.tick_hz)
        self._scenes: OrderedDict[int, tuple[Scene, DriveTruth, str, str | None]] = OrderedDict()
        self.poses: list[tuple[float, float, float]] = []
        self._record()

    def _record(self) -> None:
        """Snapshot the world's current frame (and its pose) before the next tick."""
        w = self.world
        scene = snapshot(w)
        truth = truth_of(w, scene)
        self._scenes[w.frame] = (scene, truth, w.ep.instruction, self._notice())
        while len(self._scenes) > _KEEP:
            self._scenes.popitem(last=False)
        self.poses.append((truth.x, truth.y, truth.theta))

    def _notice(self) -> str | None:
        """The notice of an event that began in the tick that led to this frame."""
        w = self.world
        ep = w.ep
        began = lambda t_event: w.t - 2 * w.dt + 1e-9 < t_event <= w.t - w.dt + 1e-9
        if ep.light is not None and ep.light.t0 is not None and began(ep.light.t0):
            return NOTICES["light"]
        i = w.cars.index(ep.lead) if ep.lead is not None else None
        if i is not None and ep.kind == "follow_stop" and began(w.cars.stop_at[i]):
            return NOTICES["brake"]
        return None

    def _advance_to(self, i: int) -> None:
        if i < self.world.frame - _KEEP + 1 and i not in self._scenes:
            self._reset()                                # an old frame: simulate again
        while self.world.frame < i:
            self.world.step()
            self._record()

    def scene_at(self, i: int) -> tuple[Scene, DriveTruth, str, str | None]:
        """(snapshot, truth, instruction, notice) of frame i."""
        if i < 0:
            raise IndexError(f"frame {i} < 0")
        self._advance_to(i)
        return self._scenes[i]

    def frame_at(self, i: int) -> Frame:
        """Frame i of this drive (pure: same seed and i give equal arrays)."""
        scene, truth, instruction, notice = self.scene_at(i)
        images = renderer().render(scene)
        lidar = sweep(scene, np.random.default_rng((self.seed, i, 5)))
        if self.instructions is not None:
            instruction = self.instructions[(i // self.instruction_every) % len(self.instructions)]
            truth = replace(truth, end=False)
        return Frame(front=images["front"], left=images["left"], right=images["right"],
                     rear=images["rear"], lidar=lidar, speed=float(truth.speed),
                     instruction=instruction, notice=notice, timestamp=i / self.tick_hz,
                     truth=truth)

    def waypoints_at(self, i: int) -> np.ndarray:
        """Ground-truth waypoints [5, 2] of frame i (m; +x right, forward -y)."""
        step = max(1, round(0.5 * self.tick_hz))
        self.scene_at(i + 5 * step)
        return waypoints_from_poses(np.array(self.poses), i, self.tick_hz)

    def next_frame(self) -> Frame:
        frame = self.frame_at(self.index)
        self.index += 1
        return frame

    def __iter__(self) -> "SyntheticSource":
        return self

    def __next__(self) -> Frame:
        return self.next_frame()


SOURCE_FORMS = "'synthetic', 'synthetic:SEED' or 'replay:DIR'"


def open_source(spec: str, tick_hz: float = 10.0) -> SyntheticSource | ReplaySource:
    """'synthetic' | 'synthetic:SEED' | 'replay:DIR' -> a source (ValueError otherwise)."""
    kind, sep, arg = spec.partition(":")
    if kind == "synthetic" and not sep:
        return SyntheticSource(tick_hz=tick_hz)
    if kind == "synthetic" and arg.strip().lstrip("-").isdigit():
        seed = arg.strip()
        if not seed.isascii() or not seed.isdigit() or int(seed[:20]) >= 2**63:
            raise ValueError(f"source {spec!r}: SEED must be an integer in 0..2^63-1")
        return SyntheticSource(seed=int(seed), tick_hz=tick_hz)
    if kind == "replay" and arg:
        return ReplaySource(arg, tick_hz=tick_hz)
    raise ValueError(f"unknown source {spec!r}; use {SOURCE_FORMS}")


__all__ = ["DEFAULT_INSTRUCTIONS", "DEFAULT_NOTICES", "ReplaySource", "SourceError",
           "SyntheticSource", "open_source"]
