"""Procedural side-view tabletop scene: a 2-link arm with a wrist and a two-finger gripper,
a table, one manipulated object, a goal (a flat patch, or a base block for stacking) and
0-2 distractors.  World units: x to the right, y up from the table top, both in [0, 1]
of the image width; the camera maps them to pixels with a per-episode offset/scale jitter.
Drawing uses OpenCV anti-aliased primitives with sub-pixel (shift=4) coordinates.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

SHIFT = 4
ONE = 1 << SHIFT

COLORS = {  # name -> RGB
    "red": (210, 45, 40), "green": (50, 170, 70), "blue": (45, 85, 205), "yellow": (230, 200, 40),
    "orange": (235, 130, 30), "purple": (140, 60, 170), "cyan": (40, 185, 200), "pink": (230, 110, 170),
}
SHAPES = ("block", "cylinder", "ball")


@dataclass
class Scene:
    H: int
    W: int
    table_y: float            # table top, in world y=0 -> pixel row
    scale: float              # pixels per world unit (x and y)
    off_x: float              # pixel offset of world x=0
    base_x: float             # robot base (world x)
    link1: float
    link2: float
    wrist: float              # wrist->palm length (gripper hangs straight down)
    finger: float             # finger length
    obj_shape: str
    obj_color: tuple
    obj_w: float              # object width (world)
    obj_h: float              # object height (world)
    goal_kind: str            # "patch" | "block"
    goal_color: tuple
    goal_x: float
    goal_w: float
    goal_h: float             # 0 for a patch
    wall: tuple
    table: tuple
    arm_color: tuple
    brightness: float
    distractors: list = field(default_factory=list)   # (shape, color, x, w, h)
    _bg: np.ndarray | None = None
    _lut: np.ndarray | None = None

    # ---------------------------------------------------------------- mapping
    def px(self, x: float, y: float) -> tuple[int, int]:
        """World (x, y) -> fixed-point pixel coordinates for cv2 with shift=SHIFT."""
        u = self.off_x + x * self.scale
        v = self.table_y - y * self.scale
        return int(round(u * ONE)), int(round(v * ONE))

    # ---------------------------------------------------------------- kinematics
    def ik(self, ex: float, ey: float) -> tuple[float, float, float]:
        """Joint angles (q1 shoulder, q2 elbow, q3 wrist) putting the fingertip centre at (ex, ey)
        with the gripper pointing down.  Elbow-up solution; targets are clamped to the reach."""
        wx, wy = ex, ey + self.wrist + self.finger
        dx, dy = wx - self.base_x, wy - self.base_h
        d = np.hypot(dx, dy)
        rmax = self.link1 + self.link2 - 1e-6
        if d > rmax:
            dx, dy, d = dx * rmax / d, dy * rmax / d, rmax
        c2 = np.clip((d * d - self.link1 ** 2 - self.link2 ** 2) / (2 * self.link1 * self.link2), -1, 1)
        s = 1.0 if dx >= 0 else -1.0
        q2 = -s * np.arccos(c2)
        q1 = np.arctan2(dy, dx) - np.arctan2(self.link2 * np.sin(q2), self.link1 + self.link2 * np.cos(q2))
        q3 = -np.pi / 2 - q1 - q2
        return float(q1), float(q2), float(q3)

    @property
    def base_h(self) -> float:
        return 0.12

    def fk(self, q1: float, q2: float, q3: float):
        b = np.array([self.base_x, self.base_h])
        e = b + self.link1 * np.array([np.cos(q1), np.sin(q1)])
        w = e + self.link2 * np.array([np.cos(q1 + q2), np.sin(q1 + q2)])
        a = q1 + q2 + q3
        p = w + self.wrist * np.array([np.cos(a), np.sin(a)])
        return b, e, w, p, a

    # ---------------------------------------------------------------- drawing
    def _rect(self, img, x0, y0, x1, y1, color):
        pts = np.array([self.px(x0, y0), self.px(x1, y0), self.px(x1, y1), self.px(x0, y1)], np.int32)
        cv2.fillConvexPoly(img, pts, color, cv2.LINE_AA, SHIFT)

    def _thick(self, img, p, q, width, color):
        """A thick segment as a filled quad with round caps."""
        p, q = np.asarray(p, float), np.asarray(q, float)
        d = q - p
        L = np.hypot(*d) + 1e-9
        nrm = np.array([-d[1], d[0]]) / L * width / 2
        pts = np.array([self.px(*(p + nrm)), self.px(*(q + nrm)), self.px(*(q - nrm)), self.px(*(p - nrm))], np.int32)
        cv2.fillConvexPoly(img, pts, color, cv2.LINE_AA, SHIFT)
        r = int(round(width / 2 * self.scale * ONE))
        cv2.circle(img, self.px(*p), r, color, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(img, self.px(*q), r, color, -1, cv2.LINE_AA, SHIFT)

    def draw_object(self, img, shape, color, cx, y_bottom, w, h):
        shade = tuple(int(c * 0.7) for c in color)
        if shape == "block":
            self._rect(img, cx - w / 2, y_bottom, cx + w / 2, y_bottom + h, color)
            self._rect(img, cx - w / 2, y_bottom + h * 0.8, cx + w / 2, y_bottom + h, tuple(min(255, int(c * 1.15)) for c in color))
            self._rect(img, cx + w * 0.3, y_bottom, cx + w / 2, y_bottom + h, shade)
        elif shape == "cylinder":
            self._rect(img, cx - w / 2, y_bottom, cx + w / 2, y_bottom + h, color)
            ax = (int(round(w / 2 * self.scale * ONE)), int(round(w * 0.18 * self.scale * ONE)))
            cv2.ellipse(img, self.px(cx, y_bottom + h), ax, 0, 0, 360, tuple(min(255, int(c * 1.2)) for c in color), -1, cv2.LINE_AA, SHIFT)
            cv2.ellipse(img, self.px(cx, y_bottom), ax, 0, 0, 180, color, -1, cv2.LINE_AA, SHIFT)
        else:  # ball
            r = int(round(h / 2 * self.scale * ONE))
            cv2.circle(img, self.px(cx, y_bottom + h / 2), r, color, -1, cv2.LINE_AA, SHIFT)
            cv2.circle(img, self.px(cx - w * 0.15, y_bottom + h * 0.65), max(ONE, r // 3),
                       tuple(min(255, int(c * 1.35) + 20) for c in color), -1, cv2.LINE_AA, SHIFT)

    def background(self) -> np.ndarray:
        if self._bg is not None:
            return self._bg
        H, W = self.H, self.W
        img = np.empty((H, W, 3), np.uint8)
        ty = int(round(self.table_y))
        grad = np.linspace(1.08, 0.9, H)[:, None, None]
        img[:] = np.clip(np.array(self.wall)[None, None, :] * grad, 0, 255).astype(np.uint8)
        img[ty:] = np.array(self.table, np.uint8)
        img[ty:ty + 1] = np.clip(np.array(self.table) * 1.25, 0, 255).astype(np.uint8)
        # table front edge shading
        img[min(H - 1, ty + max(2, H // 8)):] = (np.array(self.table) * 0.75).astype(np.uint8)
        # goal
        if self.goal_kind == "patch":
            self._rect(img, self.goal_x - self.goal_w / 2, -0.006, self.goal_x + self.goal_w / 2, 0.006, self.goal_color)
            cv2.ellipse(img, self.px(self.goal_x, 0.0), (int(self.goal_w / 2 * self.scale * ONE), int(0.025 * self.scale * ONE)),
                        0, 0, 360, self.goal_color, -1, cv2.LINE_AA, SHIFT)
        else:
            self.draw_object(img, "block", self.goal_color, self.goal_x, 0.0, self.goal_w, self.goal_h)
        for shape, color, x, w, h in self.distractors:
            self.draw_object(img, shape, color, x, 0.0, w, h)
        # robot base (pedestal)
        self._rect(img, self.base_x - 0.06, 0.0, self.base_x + 0.06, self.base_h * 0.6, tuple(int(c * 0.6) for c in self.arm_color))
        self._bg = img
        g = np.clip(np.arange(256) * self.brightness, 0, 255).astype(np.uint8)
        self._lut = g
        return img

    def render(self, q, grip_sep: float, obj_xy: tuple[float, float], arm_behind_object: bool = False) -> np.ndarray:
        """One RGB frame: arm at joint angles q, finger separation grip_sep (world units),
        object with bottom-centre at obj_xy."""
        img = self.background().copy()
        if arm_behind_object:
            self._draw_arm(img, q, grip_sep)
            self.draw_object(img, self.obj_shape, self.obj_color, obj_xy[0], obj_xy[1], self.obj_w, self.obj_h)
        else:
            self.draw_object(img, self.obj_shape, self.obj_color, obj_xy[0], obj_xy[1], self.obj_w, self.obj_h)
            self._draw_arm(img, q, grip_sep)
        return cv2.LUT(img, self._lut)

    def _draw_arm(self, img, q, sep):
        b, e, w, p, a = self.fk(*q)
        dark = tuple(int(c * 0.55) for c in self.arm_color)
        self._thick(img, b, e, 0.05, self.arm_color)
        self._thick(img, e, w, 0.04, tuple(int(c * 0.85) for c in self.arm_color))
        self._thick(img, w, p, 0.025, dark)
        cv2.circle(img, self.px(*e), int(0.022 * self.scale * ONE), dark, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(img, self.px(*w), int(0.018 * self.scale * ONE), dark, -1, cv2.LINE_AA, SHIFT)
        # palm (horizontal bar) and two fingers hanging down
        half = sep / 2 + 0.012
        self._thick(img, (p[0] - half, p[1]), (p[0] + half, p[1]), 0.016, dark)
        finger_col = (70, 70, 78)
        for sgn in (-1, 1):
            fx = p[0] + sgn * (sep / 2 + 0.006)
            self._thick(img, (fx, p[1]), (fx, p[1] - self.finger), 0.012, finger_col)


def random_scene(rng: np.random.Generator, H: int, W: int, family: str) -> tuple[Scene, dict]:
    """A randomised scene for one episode; returns the scene and naming info for the instruction."""
    names = list(COLORS)
    oc, gc = rng.choice(len(names), 2, replace=False)
    shape = "block" if family == "stack" else SHAPES[int(rng.integers(len(SHAPES)))]
    side = 1 if rng.random() < 0.5 else -1      # base on the left (1) or on the right (-1)
    base_x = 0.5 - side * 0.34
    ox = 0.5 - side * rng.uniform(-0.02, 0.1)
    gx = 0.5 + side * rng.uniform(0.12, 0.24)
    if family == "push":
        ox = 0.5 - side * rng.uniform(0.0, 0.1)
        gx = ox + side * rng.uniform(0.16, 0.24)
    size = rng.uniform(0.09, 0.12)
    obj_h = size * (1.0 if shape != "cylinder" else rng.uniform(1.1, 1.4))
    if shape == "ball":
        obj_h = size
    wall = tuple(int(v) for v in rng.integers(120, 230, size=3))
    table = tuple(int(v) for v in (np.array([120, 90, 60]) * rng.uniform(0.7, 1.3) + rng.integers(-15, 15, 3)).clip(20, 235))
    arm = tuple(int(v) for v in rng.choice([(220, 220, 225), (240, 150, 40), (90, 110, 140), (200, 60, 60)]) )
    scale = W * rng.uniform(0.95, 1.03)
    sc = Scene(H=H, W=W, table_y=H * rng.uniform(0.8, 0.86), scale=scale,
               off_x=W * rng.uniform(-0.02, 0.02) + (W - scale) / 2,
               base_x=base_x, link1=0.36, link2=0.33, wrist=0.04, finger=0.05,
               obj_shape=shape, obj_color=COLORS[names[oc]], obj_w=size, obj_h=obj_h,
               goal_kind="block" if family == "stack" else "patch", goal_color=COLORS[names[gc]],
               goal_x=gx, goal_w=size * (1.1 if family == "stack" else rng.uniform(1.6, 2.2)),
               goal_h=size * 0.9 if family == "stack" else 0.0,
               wall=wall, table=table, arm_color=arm, brightness=float(rng.uniform(0.8, 1.15)))
    # distractors away from the object/goal/base
    for _ in range(int(rng.integers(0, 3))):
        for _try in range(10):
            dx = rng.uniform(0.08, 0.92)
            if min(abs(dx - ox), abs(dx - gx)) > 0.12 and abs(dx - base_x) > 0.1 and \
                    all(abs(dx - d[2]) > 0.08 for d in sc.distractors):
                dc = names[int(rng.choice([i for i in range(len(names)) if i not in (oc, gc)]))]
                ds = SHAPES[int(rng.integers(len(SHAPES)))]
                w = rng.uniform(0.04, 0.06)
                sc.distractors.append((ds, COLORS[dc], dx, w, w))
                break
    info = {"object_color": names[oc], "goal_color": names[gc], "shape": shape, "ox": float(ox), "side": side}
    return sc, info
