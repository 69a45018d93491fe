"""Player identities from per-camera detections: one id per player across cameras and frames.

The tracker works on the pitch, not in the images, because the cameras are calibrated: a player is a point (the
middle of the body, about 1 m up) that every camera sees. Each frame:

1. every track predicts where it is (constant velocity);
2. per camera, tracks and detections are paired by an assignment (``scipy.optimize.linear_sum_assignment``) on the
   distance between the track's predicted centre, projected, and the detection's centroid, in units of the player's
   expected height there;
3. a track left without a detection whose predicted centre falls inside a paired detection shares it: the players
   have merged in that camera, and that detection becomes unknown foreground (255, "possibly occluding" in the
   capture format). A shared detection never moves a track, so identities come through a crossing on the other
   cameras, or on the prediction where every camera sees the players merged;
4. a track moves to the point nearest the rays through the centroids of its own detections (two cameras or more),
   or along its own camera's ray at its height (one camera);
5. detections no track explains start tracks: pairs from two cameras whose centroid rays meet (within
   ``birth_gap_m``) at a body's height, and single detections otherwise.

At the end, tracks seen too briefly or by one camera only (a scoreboard, a ball boy behind the goal) are not
players: their pixels become unknown foreground. Players are numbered 1, 2, ... in order of first appearance.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .format import UNKNOWN_LABEL
from .segment import PLAYER_HEIGHT_M, Detection, ground_point, point_at_height

UNKNOWN = UNKNOWN_LABEL  # unknown foreground, possibly occluding (255 in an 8-bit mask)
CENTRE_HEIGHT_M = 0.95  # the middle of a standing player's silhouette
CENTRE_RANGE_M = (0.3, 2.0)  # where a body's centre can be: lying down to the top of a header


@dataclass
class TrackerSettings:
    gate: float = 0.6  # largest centroid distance, in expected player heights, of a track and its detection
    birth_gap_m: float = 0.6  # largest distance between two cameras' centroid rays that start a track together
    max_missed: int = 12  # frames a track survives unseen by every camera
    min_frames: int = 5  # frames a track must be seen on its own to be a player
    min_cameras: int = 2  # cameras that must see a track on its own at least once


@dataclass
class Track:
    key: int
    position: np.ndarray  # (3,) centre of the body
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    missed: int = 0
    seen_frames: int = 0
    cameras: set = field(default_factory=set)
    first_frame: int = 0
    alive: bool = True


def closest_point(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares point nearest a set of rays, and the RMS distance of the rays from it."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(origins, directions):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    point = np.linalg.lstsq(A, b, rcond=None)[0]
    gaps = [np.linalg.norm((np.eye(3) - np.outer(d, d)) @ (point - o)) for o, d in zip(origins, directions)]
    return point, float(np.sqrt(np.mean(np.square(gaps))))


def _ray(camera: Camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    origin, direction = camera.rays(np.asarray(uv, dtype=np.float64)[None])
    return origin, direction[0]


def _projected(camera: Camera, centre: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The track's centre in the image and a standing player's height there (None when behind the camera)."""
    feet = centre * [1.0, 1.0, 0.0]
    uv, z = camera.project_with_depth(np.array([centre, feet, feet + [0.0, 0.0, PLAYER_HEIGHT_M]]))
    if (z <= 0).any():
        return None
    return uv[0], max(float(np.linalg.norm(uv[2] - uv[1])), 8.0)


def _share(detections: list[Detection], key: int, uv: np.ndarray, height: float) -> None:
    """A track whose centre falls inside (a margin around) a claimed detection shares it: merged players. A
    detection that is one person's own mask is never shared: the track is hidden behind that person, or missed."""
    margin = 0.15 * height
    for d in detections:
        if getattr(d, "one_person", False):
            continue
        x0, y0, x1, y1 = d.bbox()
        if d.players and x0 - margin <= uv[0] <= x1 + margin and y0 - margin <= uv[1] <= y1 + margin:
            d.players.append(key)
            return


def _body_centre(point: np.ndarray) -> np.ndarray:
    point = np.asarray(point, dtype=np.float64).copy()
    point[2] = np.clip(point[2], *CENTRE_RANGE_M)
    return point


class Tracker:
    """Feed it one frame at a time with :meth:`step`; read the labels with :meth:`finish`."""

    def __init__(self, cameras: list[Camera], settings: TrackerSettings | None = None):
        self.cameras = cameras
        self.settings = settings or TrackerSettings()
        self.tracks: list[Track] = []
        self.frames: list[list[list[Detection]]] = []  # per frame, per camera, the player-sized detections

    def step(self, per_camera: list[list[Detection]]) -> None:
        from scipy.optimize import linear_sum_assignment

        s = self.settings
        f = len(self.frames)
        self.frames.append(per_camera)
        alive = [t for t in self.tracks if t.alive]
        predicted = {t.key: t.position + t.velocity for t in alive}
        own: dict[int, list[tuple[int, Detection]]] = {t.key: [] for t in alive}
        shared: set[int] = set()
        for k, (camera, dets) in enumerate(zip(self.cameras, per_camera)):
            for d in dets:
                d.players = []
            views = {t.key: _projected(camera, predicted[t.key]) for t in alive}
            keys = [key for key, v in views.items() if v is not None]
            if keys and dets:
                cost = np.full((len(keys), len(dets)), 1e6)
                for i, key in enumerate(keys):
                    uv, height = views[key]
                    for j, d in enumerate(dets):
                        cost[i, j] = np.linalg.norm(d.centroid - uv) / height
                rows, cols = linear_sum_assignment(cost)
                paired = set()
                for i, j in zip(rows, cols):
                    if cost[i, j] < s.gate:
                        dets[j].players.append(keys[i])
                        paired.add(keys[i])
                for key in keys:
                    if key not in paired:
                        _share(dets, key, *views[key])
            for d in dets:
                if len(d.players) == 1:
                    own[d.players[0]].append((k, d))
                for key in d.players if len(d.players) > 1 else []:
                    shared.add(key)
        for t in alive:
            mine = own[t.key]
            new = None
            if len(mine) >= 2:
                rays = [_ray(self.cameras[k], d.centroid) for k, d in mine]
                new = _body_centre(closest_point(np.array([r[0] for r in rays]), np.array([r[1] for r in rays]))[0])
            elif len(mine) == 1:
                k, d = mine[0]
                new = point_at_height(self.cameras[k], d.centroid, t.position[2])
            if new is not None:
                t.velocity = 0.5 * t.velocity + 0.5 * (new - t.position) * [1.0, 1.0, 0.0]
                t.position = new
                t.missed = 0
                t.seen_frames += 1
                t.cameras.update(k for k, _d in mine)
            else:
                t.position = predicted[t.key]
                if t.key not in shared:
                    t.missed += 1
                    t.velocity *= 0.8
                if t.missed > s.max_missed:
                    t.alive = False
        self._births(f, per_camera)

    def _births(self, f: int, per_camera: list[list[Detection]]) -> None:
        s = self.settings
        free = [(k, d) for k, dets in enumerate(per_camera) for d in dets if not d.players]
        if not free:
            return
        rays = {id(d): _ray(self.cameras[k], d.centroid) for k, d in free}
        pairs = []
        for a in range(len(free)):
            for b in range(a + 1, len(free)):
                (ka, da), (kb, db) = free[a], free[b]
                if ka == kb:
                    continue
                ra, rb = rays[id(da)], rays[id(db)]
                point, gap = closest_point(np.array([ra[0], rb[0]]), np.array([ra[1], rb[1]]))
                if gap < s.birth_gap_m and 0.2 < point[2] < CENTRE_RANGE_M[1]:
                    # two players make four plausible pairs between two cameras; the wrong ones disagree with the
                    # other cameras and with where the feet touch the pitch
                    cost = gap / s.birth_gap_m + self._elsewhere(point, {ka, kb}, free)
                    ga, gb = ground_point(self.cameras[ka], da.foot), ground_point(self.cameras[kb], db.foot)
                    if ga is not None and gb is not None:
                        cost += min(np.linalg.norm((ga - gb)[:2]) / 2.0, 1.0)
                    pairs.append((cost, a, b, point))
        used = set()
        groups = []
        for _cost, a, b, point in sorted(pairs, key=lambda p: p[0]):
            if a in used or b in used:
                continue
            used.update((a, b))
            groups.append(([a, b], point))
        for group, point in groups:  # a third camera joins when its ray passes by the pair's point
            cams = {free[i][0] for i in group}
            for i, (k, d) in enumerate(free):
                if i in used or k in cams:
                    continue
                o, dr = rays[id(d)]
                if np.linalg.norm((np.eye(3) - np.outer(dr, dr)) @ (point - o)) < s.birth_gap_m:
                    group.append(i)
                    used.add(i)
                    cams.add(k)
        births = []
        for group, _point in groups:
            members = [free[i] for i in group]
            r = [rays[id(d)] for _k, d in members]
            point, _gap = closest_point(np.array([x[0] for x in r]), np.array([x[1] for x in r]))
            births.append((point, members))
        for i, (k, d) in enumerate(free):
            if i not in used:
                point = point_at_height(self.cameras[k], d.centroid, CENTRE_HEIGHT_M)
                if point is not None:
                    births.append((point, [(k, d)]))
        taken = [t.position for t in self.tracks if t.alive]
        born = []
        for point, members in births:
            point = _body_centre(point)
            # a second pair of cameras on a player born in this frame (four cameras make two pairs of one body):
            # that player's, seen by those cameras too
            twin = next((i for i, (t, cams) in enumerate(born) if np.linalg.norm((point - t.position)[:2])
                         < s.birth_gap_m and not cams & {k for k, _d in members}), None)
            if twin is not None:
                track, cams = born[twin]
                for k, d in members:
                    d.players = [track.key]
                    track.cameras.add(k)
                    cams.add(k)
                continue
            if any(np.linalg.norm((point - p)[:2]) < 0.8 for p in taken):
                for _k, d in members:  # an existing player's stray part, or a second look at one: unknown
                    d.players = [-1]
                continue
            track = Track(len(self.tracks), point, first_frame=f, seen_frames=1, cameras={k for k, _d in members})
            self.tracks.append(track)
            taken.append(point)
            for _k, d in members:
                d.players = [track.key]
            born.append((track, {k for k, _d in members}))
        # a player born where another camera sees it merged with one just born: that detection is shared
        for track, cams in born:
            for k, camera in enumerate(self.cameras):
                if k in cams:
                    continue
                view = _projected(camera, track.position)
                if view is None:
                    continue
                _share([d for d in per_camera[k] if d.players and d.players[0] != track.key], track.key, *view)

    def _elsewhere(self, point: np.ndarray, cameras: set, free) -> float:
        """How badly the other cameras' free detections agree with a body centred at ``point`` (0 to 1 each)."""
        total = 0.0
        for k, camera in enumerate(self.cameras):
            if k in cameras:
                continue
            view = _projected(camera, point)
            if view is None or not camera.looks_at(point[None])[0]:
                continue
            uv, height = view
            near = [np.linalg.norm(d.centroid - uv) / height for kk, d in free if kk == k]
            total += min(min(near, default=1.0) / self.settings.gate, 1.0)
        return total

    def finish(self) -> tuple[dict[int, int], list[Track]]:
        """The player id of each kept track key (1, 2, ... by first appearance, then left to right) and the tracks."""
        s = self.settings
        kept = [t for t in self.tracks if t.seen_frames >= s.min_frames and len(t.cameras) >= s.min_cameras]
        kept.sort(key=lambda t: (t.first_frame, t.position[0]))
        return {t.key: i + 1 for i, t in enumerate(kept)}, kept

    def labels_of(self, ids: dict[int, int], frame: int, camera: int) -> list[tuple[Detection, int]]:
        """(detection, label) of one frame and camera: the player's id, or UNKNOWN for merged and unexplained ones."""
        out = []
        for d in self.frames[frame][camera]:
            # a track that is no player (seen briefly, or by one camera) occludes no one: a detection it shared with
            # one player is that player's
            kept = {key for key in d.players if key in ids}
            if len(kept) == 1 and all(key in ids or key >= 0 for key in d.players):
                out.append((d, ids[kept.pop()]))
            else:
                out.append((d, UNKNOWN))
        return out
