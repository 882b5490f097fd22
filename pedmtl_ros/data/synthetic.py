"""
Mini-PIE: a synthetic street world written in the exact PIE layout.

An ego camera drives along a street at 30 fps. The world holds the paper's four detector
classes: articulated pedestrians with a gait, crosswalks, parked and moving vehicles (which
occlude pedestrians), and traffic lights whose state cycles. Intention shows in behaviour over
time, as PIE defines it:

- *crossers* walk along the sidewalk, turn towards the road, slow down at the curb, look at the
  ego car, then cross;
- *waiters* intend to cross but stand at the curb while the car light is green: intention
  without the action (``crossing`` 0);
- *parallel walkers*, *bus-stop waiters* and *groups* have no intention to cross
  (``crossing`` -1).

Optionally pedestrians replay real JAAD tracks (box sequences with their action, look and
cross labels), so that their motion statistics are real.

The output is read by :class:`~pedmtl_ros.data.pie.PieDataset` like real PIE:
``PIE_clips/setXX/video_XXXX.mp4`` and the three annotation folders. The same seed gives the
same dataset.
"""

from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import shutil
import tempfile

import cv2
import numpy as np
from pedmtl_ros.data import pie
from pedmtl_ros.data.cvat import cvat_xml, CvatVideo, Track
from pedmtl_ros.errors import InputError

PIE_F = 1004.8374471951423  # focal length at 1920 px
CAM_HEIGHT = 1.27
HORIZON = 0.531  # cy / height of PIE's calibration
ROAD_HALF = 3.5
CURB = 3.7
SIDEWALK = (4.0, 7.0)
SETS = ('set01', 'set02', 'set03', 'set04', 'set05', 'set06')
KINDS = ('crosser', 'waiter', 'parallel', 'bus_stop', 'group')
KIND_WEIGHTS = (0.3, 0.15, 0.3, 0.1, 0.15)


@dataclass(frozen=True)
class SynthConfig:
    """
    What to generate.

    :param videos: the number of videos, spread round-robin over set01..set06
    :param seconds: the length of each video
    :param seed: the base seed (video ``i`` uses ``seed * 1000 + i``)
    :param width: frame width (PIE: 1920)
    :param height: frame height (PIE: 1080)
    :param pedestrians: ``(min, max)`` pedestrians with intention labels per video
    :param jaad_root: a JAAD root whose pedestrian tracks some pedestrians replay, or ``None``
    :param jaad_fraction: the share of pedestrians replaying JAAD tracks when ``jaad_root``
        is given
    :param sets: the sets to spread videos over
    """

    videos: int = 12
    seconds: float = 10.0
    seed: int = 0
    width: int = 1920
    height: int = 1080
    pedestrians: tuple = (3, 6)
    jaad_root: str = None
    jaad_fraction: float = 0.3
    sets: tuple = SETS

    def __post_init__(self):
        """
        Check the values.

        :raises ValueError: for non-positive sizes or counts
        """
        if self.videos < 1 or self.seconds <= 0 or self.width < 64 or self.height < 36:
            raise ValueError('need videos >= 1, seconds > 0 and a frame of at least 64x36')
        if not 1 <= self.pedestrians[0] <= self.pedestrians[1]:
            raise ValueError(f'bad pedestrian range {self.pedestrians}')
        if not set(self.sets) <= set(SETS):
            raise ValueError(f'sets must be among {SETS}')


@dataclass
class Camera:
    """A level pinhole camera at ``CAM_HEIGHT`` above the road, looking along +Z."""

    width: int
    height: int

    @property
    def f(self):
        """
        Give the focal length in pixels.

        :returns: PIE's focal length scaled to the frame width
        """
        return PIE_F * self.width / 1920.0

    def project(self, x, y, z):
        """
        Project world points relative to the camera.

        :param x: lateral metres (right positive)
        :param y: height above the ground in metres
        :param z: forward metres (must be positive)
        :returns: ``(u, v)`` pixels
        """
        u = self.width / 2 + self.f * np.asarray(x) / np.asarray(z)
        v = self.height * HORIZON + self.f * (CAM_HEIGHT - np.asarray(y)) / np.asarray(z)
        return u, v


@dataclass
class Agent:
    """A world object with a per-frame state, drawn and annotated frame by frame."""

    kind: str
    object_id: str
    label: str
    rows: list = field(default_factory=list)  # (frame, x1, y1, x2, y2, attrs, depth)


def _clip_box(box, width, height):
    x1, y1, x2, y2 = box
    return max(x1, 0.0), max(y1, 0.0), min(x2, width - 1.0), min(y2, height - 1.0)


class Pedestrian:
    """A walker following a behaviour script in world coordinates."""

    def __init__(self, rng, kind, side, z, fps, start_frame, frames, light):
        """
        Script the behaviour.

        :param rng: the video's random generator
        :param kind: one of :data:`KINDS`
        :param side: +1 right sidewalk, -1 left
        :param z: the world Z the behaviour centres on (a crosswalk for crossers)
        :param fps: frames per second
        :param start_frame: the first frame of the script
        :param frames: the video length
        :param light: the :class:`TrafficLight` at the crosswalk, or ``None``
        """
        self.kind = kind
        self.side = side
        self.height = rng.uniform(1.55, 1.9) if rng.random() > 0.12 else rng.uniform(1.05, 1.3)
        self.shirt = tuple(int(c) for c in rng.integers(20, 235, 3))
        self.trousers = tuple(int(c) for c in rng.integers(10, 120, 3))
        self.skin = tuple(int(c) for c in (np.array([60, 110, 170]) * rng.uniform(0.55, 1.25)
                                           ).clip(0, 255))
        self.hair = tuple(int(c) for c in rng.integers(10, 90, 3))
        self.speed = rng.uniform(1.1, 1.6)
        self.phase0 = rng.uniform(0, 2 * math.pi)
        self.fps = fps
        self.states = {}  # frame -> (x, z, facing, walking, looking, crossing)
        self.crossing_frame = None
        self.intention = {'crosser': rng.uniform(0.72, 1.0), 'waiter': rng.uniform(0.6, 0.95),
                          'parallel': rng.uniform(0.0, 0.25), 'bus_stop': rng.uniform(0.0, 0.3),
                          'group': rng.uniform(0.0, 0.3)}[kind]
        self._script(rng, z, start_frame, frames, light)

    def _script(self, rng, z, start, frames, light):
        side = self.side
        x = side * rng.uniform(SIDEWALK[0] + 0.5, SIDEWALK[1] - 0.3)
        direction = rng.choice([-1.0, 1.0])
        step = self.speed / self.fps
        f = start
        if self.kind == 'parallel':
            z0 = z - direction * step * (frames - start) / 2
            for f in range(start, frames):
                self.states[f] = (x, z0 + direction * step * (f - start),
                                  'along+' if direction > 0 else 'along-', True,
                                  rng.random() < 0.02, False)
            return
        if self.kind in ('bus_stop', 'group'):
            facing = 'camera' if self.kind == 'group' else 'road'
            for f in range(start, frames):
                looking = (f // int(self.fps * rng.uniform(1, 3) + 1)) % 4 == 0
                self.states[f] = (x, z, facing if rng.random() > 0.01 else 'along+', False,
                                  looking, False)
            return
        # crossers and waiters: walk along, turn to the road, slow at the curb, look, cross
        along = int(self.fps * rng.uniform(1.0, 3.0))
        zpos = z - direction * step * along
        for f in range(start, min(start + along, frames)):
            self.states[f] = (x, zpos + direction * step * (f - start),
                              'along+' if direction > 0 else 'along-', True, False, False)
        f = start + along
        edge = side * (CURB + 0.25)
        while abs(x - edge) > 0.05 and f < frames:
            slow = min(1.0, 0.35 + abs(x - edge) / 1.5)  # slows down near the curb
            x -= side * min(step * slow, abs(x - edge))
            self.states[f] = (x, z, 'road', True, abs(x - edge) < 1.0, False)
            f += 1
        wait = int(self.fps * rng.uniform(0.6, 2.5))
        green_for_cars = (lambda k: light is not None and light.state(k) == 'green')
        while f < frames and (wait > 0 or self.kind == 'waiter' or green_for_cars(f)):
            looking = (f // int(self.fps * 0.7)) % 3 != 2
            self.states[f] = (x, z, 'road', False, looking, False)
            wait -= 1
            f += 1
            if self.kind == 'waiter' and wait < -self.fps * 60:
                break
        self.crossing_frame = f if f < frames else None
        far = -side * (CURB + 0.6)
        while f < frames and abs(x - far) > 0.05:
            x -= side * min(step * 1.1, abs(x - far))
            self.states[f] = (x, z, 'road', True, rng.random() < 0.2, True)
            f += 1

    def draw(self, image, camera, frame, z_ego):
        """
        Draw the walker and give its box.

        :param image: the BGR frame to draw on
        :param camera: the :class:`Camera`
        :param frame: the frame index
        :param z_ego: the camera's world Z
        :returns: ``(box, attrs, depth)`` or ``None`` when not visible
        """
        state = self.states.get(frame)
        if state is None:
            return None
        x, zw, facing, walking, looking, crossing = state
        z = zw - z_ego
        if z < 2.5:
            return None
        (u,), (v,) = camera.project([x], [0.0], [z])
        ph = camera.f * self.height / z
        if ph < 6 or u < -ph or u > camera.width + ph:
            return None
        phase = self.phase0 + frame * 2 * math.pi * 0.9 / self.fps
        swing = math.sin(phase) if walking else 0.0
        profile = facing == 'road'
        width = ph * (0.16 if profile else 0.27)
        hip = v - 0.52 * ph
        shoulder = v - 0.82 * ph
        lw = max(1, int(ph * 0.07))
        dx = -self.side if profile else 0.0  # the road is towards -side
        # legs and arms: wide swings in profile, small ones seen from the front or back
        amp = ph * (0.16 if profile else 0.05)
        for sign in (-1, 1):
            foot = (int(u + sign * (amp * swing if profile else width * 0.25)),
                    int(v - (0 if profile else max(0.0, sign * swing) * ph * 0.04)))
            cv2.line(image, (int(u + sign * width * 0.15 * (not profile)), int(hip)), foot,
                     self.trousers, lw)
            hand = (int(u - sign * (amp * 0.8 * swing if profile else width * 0.6)),
                    int(hip + 0.05 * ph))
            cv2.line(image, (int(u + sign * width * 0.4), int(shoulder + 0.03 * ph)), hand,
                     self.shirt, max(1, lw - 1))
        cv2.rectangle(image, (int(u - width / 2), int(shoulder)), (int(u + width / 2), int(hip)),
                      self.shirt, -1)
        head_r = max(2, int(ph * 0.065))
        head = (int(u), int(v - 0.91 * ph))
        cv2.circle(image, head, head_r, self.hair, -1)
        if looking or facing in ('camera',):
            cv2.circle(image, head, max(1, int(head_r * 0.8)), self.skin, -1)
        elif profile:
            cv2.circle(image, (int(head[0] + dx * head_r * 0.45), head[1]),
                       max(1, int(head_r * 0.6)), self.skin, -1)
        elif facing == 'along-':  # walking towards the camera
            cv2.circle(image, head, max(1, int(head_r * 0.75)), self.skin, -1)
        box = (u - 0.2 * ph, v - ph, u + 0.2 * ph, v)
        attrs = {'action': 'walking' if walking else 'standing',
                 'look': 'looking' if looking else 'not-looking', 'gesture': '__undefined__',
                 'cross': ('crossing' if crossing else
                           'not-crossing' if self.kind in ('crosser', 'waiter')
                           else 'crossing-irrelevant')}
        return box, attrs, z


class ReplayPedestrian:
    """A walker drawn inside a real JAAD pedestrian's box sequence, with its labels."""

    def __init__(self, rng, track, start_frame, frames, scale):
        """
        Prepare the replay.

        :param rng: the video's random generator
        :param track: a JAAD ``pedestrian`` :class:`~pedmtl_ros.data.cvat.Track` with codes
        :param start_frame: the video frame where the replay begins
        :param frames: the video length
        :param scale: ``(sx, sy)`` from JAAD pixels (1920x1080) to this video's
        """
        self.kind = 'jaad'
        self.track = track
        self.offset = start_frame - int(track.frames[0])
        self.scale = scale
        self.shirt = tuple(int(c) for c in rng.integers(20, 235, 3))
        self.trousers = tuple(int(c) for c in rng.integers(10, 120, 3))
        self.skin = (120, 160, 200)
        crosses = bool((track.codes['cross'] == 1).any())
        self.intention = rng.uniform(0.7, 1.0) if crosses else rng.uniform(0.0, 0.3)
        cross_at = np.flatnonzero(track.codes['cross'] == 1)
        self.crossing_frame = (int(track.frames[cross_at[0]]) + self.offset
                               if len(cross_at) else None)
        self.kind_label = 'crosser' if crosses else 'parallel'
        self.index = {int(f) + self.offset: i for i, f in enumerate(track.frames)
                      if 0 <= int(f) + self.offset < frames}
        self.states = self.index

    def draw(self, image, camera, frame, z_ego):
        """
        Draw the replayed walker.

        :param image: the BGR frame
        :param camera: the :class:`Camera`
        :param frame: the frame index
        :param z_ego: unused (replayed boxes are in image space)
        :returns: ``(box, attrs, depth)`` or ``None``
        """
        i = self.index.get(frame)
        if i is None:
            return None
        x1, y1, x2, y2 = self.track.boxes[i] * np.array(self.scale * 2)
        ph = y2 - y1
        if ph < 6:
            return None
        u = (x1 + x2) / 2
        walking = self.track.codes['action'][i] == 1
        swing = math.sin(frame * 0.38) if walking else 0.0
        lw = max(1, int(ph * 0.07))
        for sign in (-1, 1):
            cv2.line(image, (int(u), int(y2 - 0.52 * ph)),
                     (int(u + sign * ph * 0.12 * swing + sign * 2), int(y2)), self.trousers, lw)
        cv2.rectangle(image, (int(u - 0.12 * ph), int(y2 - 0.82 * ph)),
                      (int(u + 0.12 * ph), int(y2 - 0.52 * ph)), self.shirt, -1)
        looking = self.track.codes['look'][i] == 1
        cv2.circle(image, (int(u), int(y2 - 0.91 * ph)), max(2, int(ph * 0.065)),
                   self.skin if looking else (30, 40, 60), -1)
        cross = self.track.codes['cross'][i]
        attrs = {'action': 'walking' if walking else 'standing',
                 'look': 'looking' if looking else 'not-looking', 'gesture': '__undefined__',
                 'cross': {1: 'crossing', 0: 'not-crossing'}.get(int(cross),
                                                                 'crossing-irrelevant')}
        depth = camera.f * 1.7 / max(ph, 1.0)
        return (u - 0.2 * ph, y1, u + 0.2 * ph, y2), attrs, depth


class TrafficLight:
    """A car traffic light beside a crosswalk, cycling green, yellow, red."""

    def __init__(self, rng, z, side, fps):
        """
        Set the position and the cycle.

        :param rng: the video's random generator
        :param z: world Z of the crosswalk
        :param side: +1 right of the road, -1 left
        :param fps: frames per second
        """
        self.z = z
        self.x = side * (ROAD_HALF + 0.6)
        self.cycle = [('green', int(fps * rng.uniform(3, 7))), ('yellow', int(fps * 1.0)),
                      ('red', int(fps * rng.uniform(3, 6)))]
        self.offset = int(rng.integers(0, sum(n for _, n in self.cycle)))

    def state(self, frame):
        """
        Give the light's state.

        :param frame: the frame index
        :returns: ``red``, ``yellow`` or ``green``
        """
        t = (frame + self.offset) % sum(n for _, n in self.cycle)
        for name, length in self.cycle:
            if t < length:
                return name
            t -= length
        return 'red'

    def draw(self, image, camera, frame, z_ego):
        """
        Draw pole and housing.

        :param image: the BGR frame
        :param camera: the :class:`Camera`
        :param frame: the frame index
        :param z_ego: the camera's world Z
        :returns: ``(box, attrs, depth)`` or ``None``
        """
        z = self.z - z_ego
        if z < 3:
            return None
        (u0, u1), (v0, v1) = camera.project([self.x, self.x], [0.0, 3.6], [z, z])
        scale = camera.f / z
        cv2.line(image, (int(u0), int(v0)), (int(u1), int(v1)), (70, 70, 70),
                 max(1, int(0.12 * scale)))
        w, h = 0.35 * scale, 1.0 * scale
        top = v1 - 0.2 * scale
        cv2.rectangle(image, (int(u1 - w / 2), int(top)), (int(u1 + w / 2), int(top + h)),
                      (25, 25, 25), -1)
        state = self.state(frame)
        colours = {'red': (0, 0, 255), 'yellow': (0, 200, 255), 'green': (0, 220, 0)}
        for k, name in enumerate(('red', 'yellow', 'green')):
            centre = (int(u1), int(top + h * (k + 0.5) / 3))
            on = colours[name] if name == state else (50, 50, 50)
            cv2.circle(image, centre, max(1, int(w * 0.35)), on, -1)
        return (u1 - w / 2, top, u1 + w / 2, top + h), {'type': 'regular', 'state': state}, z


class Vehicle:
    """A parked or moving car, truck or bus drawn as a box with windows and wheels."""

    DIMS = {'car': (1.8, 1.5, 4.3), 'truck': (2.3, 2.8, 7.0), 'bus': (2.5, 3.1, 11.0)}

    def __init__(self, rng, x, z, vz, fps):
        """
        Place the vehicle.

        :param rng: the video's random generator
        :param x: lateral centre
        :param z: world Z of its rear (or front, facing us)
        :param vz: world speed along Z in m/s
        :param fps: frames per second
        """
        self.type = rng.choice(['car'] * 6 + ['truck', 'bus'])
        self.x, self.z, self.vz, self.fps = x, z, vz, fps
        self.colour = tuple(int(c) for c in rng.integers(30, 230, 3))

    def draw(self, image, camera, frame, z_ego):
        """
        Draw the vehicle.

        :param image: the BGR frame
        :param camera: the :class:`Camera`
        :param frame: the frame index
        :param z_ego: the camera's world Z
        :returns: ``(box, attrs, depth)`` or ``None``
        """
        z = self.z + self.vz * frame / self.fps - z_ego
        if z < 3.0:
            return None
        w, h, _ = self.DIMS[self.type]
        (ul, ur), (vb, vt) = camera.project([self.x - w / 2, self.x + w / 2], [0.0, h], [z, z])
        if ur < 0 or ul > camera.width:
            return None
        cv2.rectangle(image, (int(ul), int(vt)), (int(ur), int(vb)), self.colour, -1)
        glass = (int(ul + (ur - ul) * 0.1), int(vt + (vb - vt) * 0.1),
                 int(ur - (ur - ul) * 0.1), int(vt + (vb - vt) * 0.45))
        cv2.rectangle(image, glass[:2], glass[2:], (90, 70, 60), -1)
        wheel = max(1, int((vb - vt) * 0.14))
        for wx in (ul + (ur - ul) * 0.18, ur - (ur - ul) * 0.18):
            cv2.circle(image, (int(wx), int(vb)), wheel, (20, 20, 20), -1)
        return (ul, vt, ur, vb), {'type': self.type}, z


def _draw_static(image, camera, z_ego, crosswalks, stops):
    h, w = image.shape[:2]
    horizon = int(h * HORIZON)
    image[:horizon] = np.linspace(235, 180, horizon, dtype=np.uint8)[:, None, None]
    image[horizon:] = (95, 100, 100)
    far, near = 120.0, 1.5

    def quad(x0, x1, z0, z1, colour):
        (ua, ub, uc, ud), (va, vb, vc, vd) = camera.project([x0, x1, x1, x0], [0, 0, 0, 0],
                                                            [z0, z0, z1, z1])
        pts = np.array([[ua, va], [ub, vb], [uc, vc], [ud, vd]], dtype=np.int32)
        cv2.fillConvexPoly(image, pts, colour)

    for side in (-1, 1):
        quad(side * SIDEWALK[0] - (0.3 if side > 0 else -0.3), side * (SIDEWALK[1] + 2.0),
             near, far, (150, 155, 160))
        # building fronts, one block every 15 m
        for block in range(int((z_ego + near) // 15), int((z_ego + far) // 15) + 1):
            z0 = max(block * 15.0 - z_ego, near)
            z1 = block * 15.0 + 13.0 - z_ego
            if z1 <= near:
                continue
            x = side * (SIDEWALK[1] + 2.0)
            (ua, ub), (va, vb) = camera.project([x, x], [0.0, 9.0], [z0, z0])
            (uc, ud), (vc, vd) = camera.project([x, x], [0.0, 9.0], [z1, z1])
            tone = 90 + 25 * ((block * 7 + (side > 0)) % 5)
            pts = np.array([[ua, va], [ub, vb], [ud, vd], [uc, vc]], dtype=np.int32)
            cv2.fillConvexPoly(image, pts, (tone, tone - 10, tone - 25))
    quad(-ROAD_HALF, ROAD_HALF, near, far, (70, 70, 72))
    # dashed centre line, fixed in the world so it streams past
    for k in range(int((z_ego + near) // 6), int((z_ego + far) // 6) + 1):
        z0, z1 = k * 6.0 - z_ego, k * 6.0 + 3.0 - z_ego
        if z1 > near:
            quad(-0.08, 0.08, max(z0, near), z1, (210, 210, 210))
    for zc in crosswalks:
        z = zc - z_ego
        if z - 2 > near:
            for k in range(7):
                x0 = -ROAD_HALF + k * 1.0 + 0.1
                quad(x0, x0 + 0.5, z - 2.0, z + 2.0, (235, 235, 235))
    for x, zs in stops:
        z = zs - z_ego
        if z > 3:
            (u0, u1), (v0, v1) = camera.project([x, x], [0.0, 2.6], [z, z])
            cv2.line(image, (int(u0), int(v0)), (int(u1), int(v1)), (80, 80, 80),
                     max(1, int(camera.f * 0.08 / z)))
            s = camera.f * 0.45 / z
            cv2.rectangle(image, (int(u1 - s), int(v1)), (int(u1 + s), int(v1 + s)),
                          (160, 90, 20), -1)


def _crosswalk_box(camera, zc, z_ego):
    z0, z1 = zc - 2.0 - z_ego, zc + 2.0 - z_ego
    if z0 < 1.6:
        return None
    us, vs = camera.project([-ROAD_HALF, ROAD_HALF, -ROAD_HALF, ROAD_HALF], [0] * 4,
                            [z0, z0, z1, z1])
    return float(min(us)), float(min(vs)), float(max(us)), float(max(vs))


def _occlusion(box, nearer):
    x1, y1, x2, y2 = box
    area = max((x2 - x1) * (y2 - y1), 1e-6)
    covered = np.zeros(1)
    for a1, b1, a2, b2 in nearer:
        iw = min(x2, a2) - max(x1, a1)
        ih = min(y2, b2) - max(y1, b1)
        if iw > 0 and ih > 0:
            covered += iw * ih
    frac = min(float(covered[0]) / area, 1.0)
    return 'none' if frac < 0.25 else 'part' if frac < 0.75 else 'full'


def _jaad_tracks(root):
    from pedmtl_ros.data.jaad import JaadDataset
    dataset = JaadDataset(root)
    tracks = []
    for video_id in dataset.videos():
        for track in dataset.annotations(video_id).tracks:
            if track.label == 'pedestrian' and len(track.frames) >= 60 and \
                    (np.diff(track.frames) == 1).all():
                tracks.append(track)
    if not tracks:
        raise InputError(str(root), 'no JAAD pedestrian track of 60 or more frames')
    return tracks


def render_video(config, index, set_id, video_id, clip_path, jaad_tracks=None):
    """
    Render one video and write its mp4.

    :param config: the :class:`SynthConfig`
    :param index: the video's index (it seeds the video)
    :param set_id: ``setXX``
    :param video_id: ``video_XXXX``
    :param clip_path: the mp4 to write
    :param jaad_tracks: JAAD pedestrian tracks to replay, or ``None``
    :returns: ``(cvat_video, attributes, speed_kmh, heading_deg)``
    :raises InputError: when the mp4 cannot be written
    """
    rng = np.random.default_rng(config.seed * 1000 + index)
    fps = pie.FPS
    frames = int(round(config.seconds * fps))
    camera = Camera(config.width, config.height)
    speed = rng.choice([0.0, rng.uniform(1.0, 3.0), rng.uniform(3.0, 6.0)])  # m/s
    z_ego = np.arange(frames) * speed / fps
    travel = float(z_ego[-1])
    crosswalks = sorted(rng.uniform(14.0, 26.0) + travel * rng.uniform(0.3, 0.8) +
                        k * rng.uniform(30, 45) for k in range(rng.integers(1, 3)))
    lights = [TrafficLight(rng, zc, rng.choice([-1, 1]), fps) for zc in crosswalks]
    stops = [(5.2 * rng.choice([-1, 1]), rng.uniform(12.0, 30.0) + travel)]
    vehicles = []
    for _ in range(rng.integers(1, 5)):  # parked, beside the curb, occluding the sidewalk
        vehicles.append(Vehicle(rng, rng.choice([-1, 1]) * (ROAD_HALF - 1.0),
                                rng.uniform(8.0, 50.0) + travel * rng.random(), 0.0, fps))
    for _ in range(rng.integers(0, 3)):  # oncoming traffic in the left lane
        vehicles.append(Vehicle(rng, -1.75, rng.uniform(40.0, 90.0), -rng.uniform(5, 11), fps))
    peds = []
    count = int(rng.integers(config.pedestrians[0], config.pedestrians[1] + 1))
    for k in range(count):
        if jaad_tracks and rng.random() < config.jaad_fraction:
            track = jaad_tracks[int(rng.integers(len(jaad_tracks)))]
            start = int(rng.integers(0, max(1, frames // 3)))
            peds.append(ReplayPedestrian(rng, track, start, frames,
                                         (config.width / 1920.0, config.height / 1080.0)))
            continue
        kind = rng.choice(KINDS, p=KIND_WEIGHTS)
        side = int(rng.choice([-1, 1]))
        light = None
        if kind in ('crosser', 'waiter'):
            which = int(rng.integers(len(crosswalks)))
            z, light = crosswalks[which] + rng.uniform(-1.5, 1.5), lights[which]
        elif kind == 'bus_stop':
            x_stop, z = stops[0]
            side = 1 if x_stop > 0 else -1
            z += rng.uniform(-1.5, 1.5)
        else:
            z = rng.uniform(10.0, 40.0) + travel * rng.uniform(0.2, 0.9)
        start = int(rng.integers(0, max(1, frames // 4)))
        peds.append(Pedestrian(rng, str(kind), side, z, fps, start, frames, light))
        if kind == 'group':  # a companion standing beside
            peds.append(Pedestrian(rng, 'group', side, z + rng.uniform(0.5, 0.9), fps, start,
                                   frames, None))
    agents = ([('pedestrian', p) for p in peds] + [('vehicle', v) for v in vehicles] +
              [('traffic_light', t) for t in lights])
    rows = {id(obj): [] for _, obj in agents}
    cw_rows = {k: [] for k in range(len(crosswalks))}
    writer = cv2.VideoWriter(str(clip_path), cv2.VideoWriter_fourcc(*'mp4v'), fps,
                             (config.width, config.height))
    if not writer.isOpened():
        raise InputError(str(clip_path), 'cannot open an mp4 writer')
    image = np.zeros((config.height, config.width, 3), np.uint8)
    try:
        for f in range(frames):
            _draw_static(image, camera, z_ego[f], crosswalks, stops)
            for k, zc in enumerate(crosswalks):
                box = _crosswalk_box(camera, zc, z_ego[f])
                if box is not None:
                    box = _clip_box(box, config.width, config.height)
                    if box[2] - box[0] > 4 and box[3] - box[1] > 1:
                        cw_rows[k].append((f, box, {}))
            drawn = []
            order = sorted(agents, key=lambda a: -_depth_hint(a[1], f, z_ego[f]))
            for label, obj in order:
                out = obj.draw(image, camera, f, z_ego[f])
                if out is not None:
                    drawn.append((label, obj, out))
            for label, obj, (box, attrs, depth) in drawn:
                clipped = _clip_box(box, config.width, config.height)
                if clipped[2] - clipped[0] < 2 or clipped[3] - clipped[1] < 4:
                    continue
                if label == 'pedestrian':
                    nearer = [_clip_box(b, config.width, config.height)
                              for lab, _, (b, _, d) in drawn if lab == 'vehicle' and d < depth]
                    attrs = dict(attrs, occlusion=_occlusion(clipped, nearer))
                rows[id(obj)].append((f, clipped, attrs))
            writer.write(image)
    finally:
        writer.release()
    tracks, attributes = _tracks(set_id, video_id, agents, rows, cw_rows, peds, frames)
    heading = np.cumsum(rng.normal(0, 0.02, frames)) + rng.uniform(0, 360)
    video = CvatVideo(video_id, frames, config.width, config.height, tracks)
    return video, attributes, np.full(frames, speed * 3.6), heading % 360


def _depth_hint(obj, frame, z_ego):
    if isinstance(obj, Vehicle):
        return obj.z + obj.vz * frame / obj.fps - z_ego
    if isinstance(obj, TrafficLight):
        return obj.z - z_ego
    if isinstance(obj, ReplayPedestrian):
        i = obj.index.get(frame)
        if i is None:
            return 0.0
        return 1.7 * PIE_F / max(obj.track.boxes[i, 3] - obj.track.boxes[i, 1], 1.0)
    state = obj.states.get(frame)
    return state[1] - z_ego if state else 0.0


def _tracks(set_id, video_id, agents, rows, cw_rows, peds, frames):
    set_no, video_no = int(set_id[3:]), int(video_id[6:])
    counters = {}
    tracks = []
    attributes = []

    def new_id(label):
        counters[label] = counters.get(label, 0) + 1
        n = counters[label]
        return f'{set_no}_{video_no}_{n}' + ('' if label == 'pedestrian' else label[0])

    def make(label, object_id, items):
        frames_ = np.array([r[0] for r in items], dtype=np.int64)
        boxes = np.array([r[1] for r in items], dtype=np.float64).reshape(-1, 4)
        keys = sorted(items[0][2]) if items else []
        attrs = {k: [r[2][k] for r in items] for k in keys}
        tracks.append(Track(label, object_id, frames_, boxes,
                            np.array([r[2].get('occlusion') == 'full' for r in items], np.int8),
                            np.ones(len(items), np.int8), attrs))

    for label, obj in agents:
        items = rows[id(obj)]
        if not items:
            continue
        object_id = new_id(label)
        make(label, object_id, items)
        if label != 'pedestrian':
            continue
        visible = [r[0] for r in items]
        first, last = visible[0], visible[-1]
        kind = getattr(obj, 'kind_label', obj.kind)
        crossing_frame = obj.crossing_frame
        if crossing_frame is not None and first < crossing_frame <= last:
            critical = crossing_frame - 1
            crossing, crossing_point = 1, crossing_frame
        else:
            critical = last
            crossing = 0 if kind in ('crosser', 'waiter') else -1
            crossing_point = last if crossing == 0 else -1
        span = critical - first
        if span < 20:  # too short to observe: unannotated, as in PIE
            continue
        exp_start = max(first, critical - int(np.clip(span, 30, 150)))
        attributes.append(pie.PedAttributes(
            object_id, round(float(obj.intention), 10), crossing, crossing_point, critical,
            exp_start, 2, 'adult', 'n/a', 'midblock' if kind != 'crosser' else 'four-way',
            'n/a', 'TW'))
    for k, items in cw_rows.items():
        if items:
            make('crosswalk', new_id('crosswalk'), items)
    return tracks, attributes


def generate(out, config):
    """
    Write a mini-PIE dataset, atomically (a temporary directory renamed at the end).

    :param out: the output root; it must not exist or be empty
    :param config: a :class:`SynthConfig`
    :returns: a list of ``(set_id, video_id)`` written
    :raises InputError: when ``out`` holds files, or a JAAD root is unusable
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(str(out), 'output exists and is not empty; choose a new directory')
    jaad_tracks = _jaad_tracks(config.jaad_root) if config.jaad_root else None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', dir=out.parent))
    written = []
    try:
        per_set = {}
        for index in range(config.videos):
            set_id = config.sets[index % len(config.sets)]
            per_set[set_id] = per_set.get(set_id, 0) + 1
            video_id = f'video_{per_set[set_id]:04d}'
            for kind in ('PIE_clips', 'annotations', 'annotations_attributes',
                         'annotations_vehicle'):
                (tmp / kind / set_id).mkdir(parents=True, exist_ok=True)
            video, attributes, speed, heading = render_video(
                config, index, set_id, video_id, tmp / 'PIE_clips' / set_id / f'{video_id}.mp4',
                jaad_tracks)
            (tmp / 'annotations' / set_id / f'{video_id}_annt.xml').write_text(
                cvat_xml(video, pie.LABELS))
            (tmp / 'annotations_attributes' / set_id / f'{video_id}_attributes.xml').write_text(
                pie.attributes_xml(attributes))
            (tmp / 'annotations_vehicle' / set_id / f'{video_id}_obd.xml').write_text(
                pie.vehicle_xml(speed, heading))
            written.append((set_id, video_id))
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return written
