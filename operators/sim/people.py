"""Where people walk: shortest paths on free floor between goals, with pauses and no collisions.

Each person walks from goal to goal (mostly points of the scene's corridors, sometimes any free
point of the area), accelerating and slowing down, pausing and turning on the spot, always at
least ``HUMAN_RADIUS`` from furniture. People are planned one after another; a leg that would bring
someone within ``CLEARANCE`` of an already planned person is replaced by another goal or a wait.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from operators.sim.paths import Polyline, fillet
from operators.sim.spec import PeopleSpec, SceneError
from operators.sim.world import HUMAN_RADIUS, World

GRID = 0.1  # planning grid, metres
CLEARANCE = 0.7  # minimum distance between two people's centres
ACCEL = 0.8  # m/s^2
TURN_RATE = np.pi  # rad/s when turning on the spot


@dataclass
class Walk:
    """One person's motion sampled at every frame (arrays of length n_frames)."""

    xy: np.ndarray  # (N, 2) floor position (between the feet)
    yaw: np.ndarray  # (N,) facing direction
    speed: np.ndarray  # (N,) m/s
    phase: np.ndarray  # (N,) gait phase, radians


class FloorPlanner:
    """8-connected shortest paths on the free floor of the area."""

    def __init__(self, world: World):
        ax0, ay0, ax1, ay1 = world.spec.area
        self.x0, self.y0 = ax0, ay0
        self.w = int(round((ax1 - ax0) / GRID))
        self.h = int(round((ay1 - ay0) / GRID))
        xs = ax0 + (np.arange(self.w) + 0.5) * GRID
        ys = ay0 + (np.arange(self.h) + 0.5) * GRID
        gx, gy = np.meshgrid(xs, ys)
        xy = np.c_[gx.ravel(), gy.ravel()]
        edge = 0.15
        inside = (xy[:, 0] > ax0 + edge) & (xy[:, 0] < ax1 - edge) & (xy[:, 1] > ay0 + edge) & (xy[:, 1] < ay1 - edge)
        free = inside & ~world.occupied_xy(xy, HUMAN_RADIUS)
        labels, n = ndimage.label(free.reshape(self.h, self.w), structure=np.ones((3, 3)))
        if n == 0:
            raise SceneError(f"scene {world.spec.name}: no free floor in the area for people to walk on")
        biggest = np.argmax(np.bincount(labels.ravel())[1:]) + 1
        self.free = labels == biggest  # (h, w): one connected walkable region
        self.cells = np.flatnonzero(self.free.ravel())
        self.index = -np.ones(self.h * self.w, np.int64)
        self.index[self.cells] = np.arange(len(self.cells))
        self.xy = xy[self.cells]
        self.graph = self._graph()

    def _graph(self):
        rows, cols, wts = [], [], []
        r, c = np.divmod(self.cells, self.w)
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            rr, cc = r + dr, c + dc
            ok = (rr >= 0) & (rr < self.h) & (cc >= 0) & (cc < self.w)
            j = np.full(len(r), -1)
            j[ok] = self.index[rr[ok] * self.w + cc[ok]]
            good = j >= 0
            rows.append(np.arange(len(r))[good])
            cols.append(j[good])
            wts.append(np.full(good.sum(), GRID * np.hypot(dr, dc)))
        n = len(self.cells)
        m = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        return (m + m.T).tocsr()

    def nearest(self, p: np.ndarray) -> int:
        """Node index of the free cell nearest to floor point ``p``."""
        return int(np.argmin(np.sum((self.xy - np.asarray(p)) ** 2, axis=1)))

    def is_free(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts).reshape(-1, 2)
        c = np.floor((pts[:, 0] - self.x0) / GRID).astype(int)
        r = np.floor((pts[:, 1] - self.y0) / GRID).astype(int)
        ok = (c >= 0) & (c < self.w) & (r >= 0) & (r < self.h)
        out = np.zeros(len(pts), bool)
        out[ok] = self.free[r[ok], c[ok]]
        return out

    def path(self, a: int, b: int) -> np.ndarray | None:
        """A smooth walkable polyline from node ``a`` to node ``b`` (dense, 2 cm steps)."""
        _, pred = dijkstra(self.graph, indices=a, return_predecessors=True)
        if b != a and pred[b] < 0:
            return None
        nodes = [b]
        while nodes[-1] != a:
            nodes.append(int(pred[nodes[-1]]))
        pts = self.xy[nodes[::-1]]
        pulled = self._string_pull(pts)
        for radius in (0.6, 0.3, 0.0):
            smooth = fillet(pulled, radius, closed=False)
            if self.is_free(smooth).all():
                return smooth
        return fillet(pts, 0.0, closed=False)

    def _string_pull(self, pts: np.ndarray) -> np.ndarray:
        """Keep only the corners needed to stay on free cells (line of sight shortcuts)."""
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self._visible(pts[i], pts[j]):
                j -= 1
            out.append(pts[j])
            i = j
        return np.array(out)

    def _visible(self, p: np.ndarray, q: np.ndarray) -> bool:
        n = max(2, int(np.linalg.norm(q - p) / (GRID * 0.25)))
        return bool(self.is_free(p + (q - p) * np.linspace(0, 1, n)[:, None]).all())


def plan_people(world: World, people: PeopleSpec, n_frames: int, fps: float, seed: int) -> tuple[list[Walk], list[float]]:
    """Walks and heights of ``people.count`` persons over ``n_frames`` frames."""
    if people.count == 0:
        return [], []
    planner = FloorPlanner(world)
    walks: list[Walk] = []
    heights: list[float] = []
    for k in range(people.count):
        rng = np.random.default_rng([seed, 7001, k])
        heights.append(float(rng.uniform(*people.height)))
        walks.append(_plan_one(world, planner, people, walks, n_frames, fps, rng, heights[-1]))
    return walks, heights


def _goal(world: World, planner: FloorPlanner, people: PeopleSpec, rng: np.random.Generator) -> int:
    corridors = world.spec.corridors
    if corridors and rng.random() >= people.wander:
        line = corridors[int(rng.integers(len(corridors)))]
        pts = np.asarray(line, dtype=np.float64)
        if rng.random() < 0.5:
            p = pts[int(rng.integers(len(pts)))]
        else:
            poly = Polyline(pts)
            p, _ = poly.at(rng.uniform(0, poly.length))
            p = p[0]
        p = p + rng.normal(0, 0.15, 2)
        return planner.nearest(p)
    return int(rng.integers(len(planner.cells)))


def _leg(path: np.ndarray, v_max: float, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, headings and speeds at frame steps along ``path`` with a trapezoid speed profile."""
    poly = Polyline(path)
    L = poly.length
    t_acc = v_max / ACCEL
    if L < v_max * t_acc:  # never reaches full speed
        v_max = np.sqrt(L * ACCEL)
        t_acc = v_max / ACCEL
    T = 2 * t_acc + (L - v_max * t_acc) / v_max
    t = np.arange(1, max(1, int(np.ceil(T * fps))) + 1) / fps
    t = np.minimum(t, T)
    s = np.where(t < t_acc, 0.5 * ACCEL * t ** 2,
                 np.where(t > T - t_acc, L - 0.5 * ACCEL * (T - t) ** 2, 0.5 * ACCEL * t_acc ** 2 + v_max * (t - t_acc)))
    v = np.where(t < t_acc, ACCEL * t, np.where(t > T - t_acc, ACCEL * (T - t), v_max))
    xy, heading = poly.at(s)
    return xy, heading, v


def _turn(yaw0: float, yaw1: float, n: int, turn_frames: int) -> np.ndarray:
    """Yaw held at ``yaw0``, then turned to ``yaw1`` over the last ``turn_frames`` of ``n`` frames."""
    d = np.mod(yaw1 - yaw0 + np.pi, 2 * np.pi) - np.pi
    out = np.full(n, yaw0)
    k = min(n, turn_frames)
    if k:
        w = (np.arange(1, k + 1) / k)
        out[n - k:] = yaw0 + d * (3 * w ** 2 - 2 * w ** 3)
    return out


def _plan_one(world: World, planner: FloorPlanner, people: PeopleSpec, others: list[Walk], n_frames: int,
              fps: float, rng: np.random.Generator, height: float) -> Walk:
    v_person = rng.uniform(*people.speed)
    # start somewhere free and away from the others
    for _ in range(200):
        here = int(rng.integers(len(planner.cells)))
        if all(np.linalg.norm(o.xy[0] - planner.xy[here]) > 1.2 for o in others):
            break
    xy = [planner.xy[here][None]]
    yaw_now = float(rng.uniform(-np.pi, np.pi))
    yaw = [np.array([yaw_now])]
    speed = [np.zeros(1)]
    frames = 1
    while frames < n_frames:
        best, best_score = None, -np.inf
        for attempt in range(8):
            goal = _goal(world, planner, people, rng)
            if np.linalg.norm(planner.xy[goal] - planner.xy[here]) < 1.0:
                continue
            path = planner.path(here, goal)
            if path is None or len(path) < 2:
                continue
            lxy, lyaw, lv = _leg(path, v_person * rng.uniform(0.9, 1.1), fps)
            turn = abs(np.mod(lyaw[0] - yaw_now + np.pi, 2 * np.pi) - np.pi)
            turn_frames = int(np.ceil(turn / TURN_RATE * fps))
            pause = rng.uniform(*people.pause_s) if rng.random() < people.pause_prob else 0.0
            wait = max(turn_frames, int(pause * fps)) + (int(rng.integers(fps, 3 * fps)) if attempt >= 4 else 0)
            cand_xy = np.vstack([np.repeat(planner.xy[here][None], wait, axis=0), lxy])
            score = _clearance(cand_xy, frames, others)
            if score >= CLEARANCE:
                best = (goal, lxy, lyaw, lv, wait, turn_frames)
                break
            if score > best_score:
                best, best_score = (goal, lxy, lyaw, lv, wait, turn_frames), score
        if best is None:  # nowhere to go: stand for a second
            xy.append(np.repeat(planner.xy[here][None], int(fps), axis=0))
            yaw.append(np.full(int(fps), yaw_now))
            speed.append(np.zeros(int(fps)))
            frames += int(fps)
            continue
        goal, lxy, lyaw, lv, wait, turn_frames = best
        xy.append(np.repeat(planner.xy[here][None], wait, axis=0))
        yaw.append(_turn(yaw_now, float(lyaw[0]), wait, turn_frames))
        speed.append(np.zeros(wait))
        xy.append(lxy)
        yaw.append(lyaw)
        speed.append(lv)
        frames += wait + len(lxy)
        here, yaw_now = goal, float(lyaw[-1])
    xy_a = np.vstack(xy)[:n_frames]
    yaw_a = np.unwrap(np.concatenate(yaw)[:n_frames])
    v_a = np.concatenate(speed)[:n_frames]
    stride = 0.78 * height
    phase = np.cumsum(v_a / fps) / stride * 2 * np.pi
    return Walk(xy_a, yaw_a, v_a, phase)


def _clearance(cand_xy: np.ndarray, start: int, others: list[Walk]) -> float:
    """Smallest distance from the candidate motion to anyone already planned, frame by frame."""
    best = np.inf
    for o in others:
        seg = o.xy[start:start + len(cand_xy)]
        if len(seg):
            best = min(best, float(np.min(np.linalg.norm(seg - cand_xy[: len(seg)], axis=1))))
    return best
