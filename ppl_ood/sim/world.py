"""The simulated world: a pybullet scene for the camera, analytic 2-D collisions for the car.

One :class:`World` per environment (and per process): its own pybullet client in ``DIRECT``
mode, the scene built from the :class:`~ppl_ood.sim.scenarios.EnvSpec` (tiled, textured wall,
floor and ceiling meshes and the objects' primitives), a front camera rendered with
``ER_TINY_RENDERER``, and the kinematic car of :mod:`ppl_ood.sim.car`.

Collisions are not queried from pybullet (it reports no contacts between static bodies, and
``getClosestPoints`` per substep is slow): the footprint discs of all ``HORIZON * SUBSTEPS``
substep poses are checked at once against the obstacles' exact 2-D signed distance
(:class:`~ppl_ood.sim.geometry.Obstacles`). :meth:`World.pybullet_distance` is the slow
pybullet cross-check used by the tests.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p

from ppl_ood.sim.car import (
    CAMERA_FAR,
    CAMERA_HEIGHT,
    CAMERA_NEAR,
    CAMERA_OFFSET,
    CAMERA_PITCH_DEG,
    CAMERA_VFOV_DEG,
    CRASH_STEP_2S,
    FOOTPRINT_OFFSETS,
    FOOTPRINT_RADIUS,
    HORIZON,
    IMAGE_SHAPE,
    SUBSTEPS,
    footprint_centres,
    footprint_centres_complex,
    substep_states,
    wrap_angle,
)
from ppl_ood.sim.geometry import Box2D, Circle2D, Obstacles
from ppl_ood.sim.layout import Part, object_parts, wall_boxes
from ppl_ood.sim.meshes import MeshBuilder
from ppl_ood.sim.scenarios import EnvSpec, ScenarioError
from ppl_ood.sim.textures import make_texture, stripe_strip, write_png

LIGHT_DIRECTION = (0.45, 0.3, 1.0)
"""Direction towards the light (TinyRenderer, no shadows)."""
LIGHT_AMBIENT, LIGHT_DIFFUSE, LIGHT_SPECULAR = 0.8, 0.3, 0.0
"""Lighting coefficients: mostly ambient so textures keep their colours."""


@dataclass(frozen=True)
class RolloutResult:
    """The outcome of one motion.

    Attributes:
        collided: uint8 (HORIZON,): ``collided[t] = 1`` if the car collided at or before step
            ``t`` (cumulative, monotone).
        poses: float64 (HORIZON + 1, 3): the start pose, then the pose after each step. After a
            crash the car stays at its last collision-free substep pose.
        end_pose: float64 (3,): ``poses[-1]``.
        crash_step: First collided step, or -1 when the motion is free.
        hit_index: What the car hit first: the index of the object in the environment's
            ``objects`` (>= 0), :data:`HIT_WALL` (-1) for a wall, :data:`HIT_NONE` (-2) when the
            motion is free. The obstacle nearest to the first footprint point inside the
            collision radius.
        hit_kind: ``"none"``, ``"wall"`` or the object's kind (``"cone"``, ``"box"``, ...).
    """

    collided: np.ndarray
    poses: np.ndarray
    end_pose: np.ndarray
    crash_step: int
    hit_index: int = -2
    hit_kind: str = "none"


#: ``hit_index`` of a wall and of a free motion.
HIT_WALL, HIT_NONE = -1, -2


class World:
    """One environment: render the front camera, roll out motions, sample free poses.

    Deterministic: the same spec gives the same geometry, textures and images.

    Args:
        spec: The environment (:func:`ppl_ood.sim.scenarios.get_env`).

    Example:
        >>> with World(get_env("textures", "train_a")) as w:  # doctest: +SKIP
        ...     pose = w.sample_free_pose(np.random.default_rng(0))
        ...     img = w.render(pose)                              # (36, 64, 3) uint8
        ...     res = w.rollout(pose, np.zeros(16))
    """

    def __init__(self, spec: EnvSpec) -> None:
        self.spec = spec
        self.cfg = spec.config
        walls = wall_boxes(self.cfg)
        self.parts: list[Part] = []
        feet: list[Box2D | Circle2D] = [b for b, _ in walls]
        owner = [HIT_WALL] * len(walls)  # per footprint: the object it belongs to, or a wall
        for k, o in enumerate(self.cfg["objects"]):
            parts, fp = object_parts(o)
            self.parts.extend(parts)
            feet.extend(fp)
            owner += [k] * len(fp)
        self.footprints = feet
        is_box = [isinstance(f, Box2D) for f in feet]
        self.obstacles = Obstacles(
            [f for f, b in zip(feet, is_box) if b], [f for f, b in zip(feet, is_box) if not b]
        )
        # the owner of each obstacle in the Obstacles order (boxes first, then circles)
        self._owner = np.array(
            [o for o, b in zip(owner, is_box) if b] + [o for o, b in zip(owner, is_box) if not b],
            dtype=np.int64,
        )
        self.clearance = float(self.cfg["clearance"])
        rects = np.asarray(self.cfg["spawn"], dtype=np.float64)  # (R, 4)
        self._spawn = rects
        area = (rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])
        self._spawn_cum = np.cumsum(area) / area.sum()  # (R,)
        self._tmp = Path(tempfile.mkdtemp(prefix="ppl_ood_sim_"))
        self.client = p.connect(p.DIRECT)
        self._finalizer = weakref.finalize(self, _cleanup, self.client, self._tmp)
        self._textures: dict[str, int] = {}
        self._collision_bodies: list[int] | None = None
        self._car_body: int | None = None
        self._build_scene(walls)
        aspect = IMAGE_SHAPE[1] / IMAGE_SHAPE[0]
        self._proj = p.computeProjectionMatrixFOV(
            CAMERA_VFOV_DEG, aspect, CAMERA_NEAR, CAMERA_FAR, physicsClientId=self.client
        )
        self.projection_matrix = self._proj
        """The camera's projection matrix (pybullet's 16-tuple)."""
        self._pitch = math.radians(CAMERA_PITCH_DEG)

    # ------------------------------------------------------------------ scene
    def _texture(self, name: str) -> int:
        if name not in self._textures:
            img = make_texture(self.cfg["textures"][name])
            path = write_png(self._tmp / f"tex_{len(self._textures)}.png", img)
            self._textures[name] = p.loadTexture(str(path), physicsClientId=self.client)
        return self._textures[name]

    def _mesh_body(self, mesh: MeshBuilder, tag: str, texture_id: int, pos=(0, 0, 0)) -> int:
        path = mesh.write(self._tmp / f"{tag}.obj")
        vs = p.createVisualShape(
            p.GEOM_MESH, fileName=str(path), rgbaColor=[1, 1, 1, 1], physicsClientId=self.client
        )
        body = p.createMultiBody(
            0,
            -1,
            vs,
            basePosition=list(pos),
            useMaximalCoordinates=True,
            physicsClientId=self.client,
        )
        p.changeVisualShape(body, -1, textureUniqueId=texture_id, physicsClientId=self.client)
        return body

    def _build_scene(self, walls: list[tuple[Box2D, str]]) -> None:
        c = self.client
        hgt = self.cfg["wall_height"]
        tex = self.cfg["textures"]
        groups: dict[str, MeshBuilder] = {}
        for b, tname in walls:
            m = groups.setdefault(tname, MeshBuilder())
            m.box_sides(b.cx, b.cy, b.yaw, b.hx, b.hy, hgt, tex[tname]["scale"])
        for k, (tname, m) in enumerate(sorted(groups.items())):
            self._mesh_body(m, f"walls_{k}", self._texture(tname))
        lo, hi = self.obstacles.aabbs()
        nw = len(walls)
        x0, y0 = lo[:nw].min(axis=0)
        x1, y1 = hi[:nw].max(axis=0)
        for name, z, up in (("floor", 0.0, True), ("ceiling", hgt, False)):
            m = MeshBuilder()
            m.horizontal(x0, y0, x1, y1, z, tex[name]["scale"], facing_up=up)
            self._mesh_body(m, name, self._texture(name))
        # Objects: few bodies, since TinyRenderer pays per body. Plain-coloured parts share one
        # mesh whose faces all sample a palette texture (one swatch per colour); textured parts
        # share one mesh per texture; cones share one mesh per band texture.
        colours = sorted({pt.color for pt in self.parts if pt.shape != "cone" and not pt.texture})
        palette_uv = {col: ((k + 0.5) / len(colours), 0.5) for k, col in enumerate(colours)}
        meshes: dict[tuple, MeshBuilder] = {}
        for pt in self.parts:
            if pt.shape == "cone":
                key = ("cone", pt.bands, pt.band_colors)
                meshes.setdefault(key, MeshBuilder()).cone(
                    pt.size[0], pt.size[1], base=pt.pos[2], at=pt.pos[:2]
                )
                continue
            key = ("texture", pt.texture) if pt.texture else ("palette",)
            uv = None if pt.texture else palette_uv[pt.color]
            m = meshes.setdefault(key, MeshBuilder())
            if pt.shape == "box":
                m.box(pt.pos, pt.yaw, pt.size, uv=uv)
            else:
                m.cylinder(pt.pos, pt.size[0], pt.size[1], uv=uv)
        for k, (key, m) in enumerate(sorted(meshes.items())):
            if key[0] == "palette":
                swatch = np.repeat(np.asarray(colours, dtype=np.uint8)[None], 4, axis=1)
                img = np.repeat(swatch, 4, axis=0)  # (4, 4 * K, 3): 4x4 pixels per colour
                path = write_png(self._tmp / "palette.png", img)
                tid = p.loadTexture(str(path), physicsClientId=c)
            elif key[0] == "cone":
                path = write_png(self._tmp / f"cone_{k}.png", stripe_strip(list(key[2]), key[1]))
                tid = p.loadTexture(str(path), physicsClientId=c)
            else:
                tid = self._texture(key[1])
            self._mesh_body(m, f"objects_{k}", tid)

    # ------------------------------------------------------------------ API
    def collides(self, poses: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether the footprint at each pose overlaps an obstacle (grown by ``margin``).

        Args:
            poses: (N, 3) poses ``(x, y, yaw)``.
            margin: Extra clearance (m).

        Returns:
            (N,) bool.
        """
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        centres = footprint_centres(poses).reshape(-1, 2)  # (N * D, 2)
        hit = self.obstacles.within(centres, FOOTPRINT_RADIUS + margin)
        return hit.reshape(len(poses), len(FOOTPRINT_OFFSETS)).any(axis=1)

    def sample_free_pose(self, rng: np.random.Generator, batch: int = 16) -> np.ndarray:
        """Rejection-sample a collision-free pose with the environment's clearance.

        Positions are uniform over the spawn rectangles (by area), yaw uniform in [-pi, pi).
        A candidate is accepted when the distance grid proves that every footprint disc is at
        least ``clearance`` from all obstacles; candidates within the grid's slack (about
        1.4 cm) of that limit are rejected, so the clearance is always met.

        Args:
            rng: The random generator (the only source of randomness).
            batch: Candidates drawn per round (the first accepted one is returned).

        Returns:
            float64 (3,) pose ``(x, y, yaw)``.

        Raises:
            ScenarioError: If no free pose is found in 10,000 rounds (the spawn region is full);
                a ``ValueError``, so the CLI prints it as one line.
        """
        rects = self._spawn
        n_disc = len(FOOTPRINT_OFFSETS)
        for _ in range(10_000):
            u = rng.random((batch, 4))
            k = np.searchsorted(self._spawn_cum, u[:, 3], side="right")
            r = rects[np.minimum(k, len(rects) - 1)]  # (B, 4)
            x = r[:, 0] + u[:, 0] * (r[:, 2] - r[:, 0])
            y = r[:, 1] + u[:, 1] * (r[:, 3] - r[:, 1])
            yaw = (u[:, 2] - 0.5) * (2 * math.pi)
            centres = footprint_centres_complex(x + 1j * y, yaw)  # (B * D, 2)
            ok = self.obstacles.surely_beyond(centres, FOOTPRINT_RADIUS + self.clearance)
            ok = ok.reshape(batch, n_disc).all(axis=1)  # (B,)
            i = int(ok.argmax())
            if ok[i]:
                return np.array([x[i], y[i], yaw[i]])
        raise ScenarioError(
            f"{self.spec.source or self.spec.scenario}: key 'env.{self.spec.name}.spawn': no "
            f"collision-free pose with clearance {self.clearance} m found in the spawn "
            "rectangles; give 'spawn' rectangles that cover free floor, or move obstacles"
        )

    def rollout(self, pose: np.ndarray, actions: np.ndarray) -> RolloutResult:
        """Drive one motion and label it.

        Args:
            pose: Start pose (3,).
            actions: Steering actions (HORIZON,) in [-1, 1] (clipped).

        Returns:
            :class:`RolloutResult`. A start pose that already collides gives all ones.
        """
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        actions = np.asarray(actions, dtype=np.float64).reshape(-1)
        if actions.shape[0] != HORIZON:
            raise ValueError(f"actions: expected shape ({HORIZON},), got {actions.shape}")
        z, th = substep_states(pose, actions)  # (1 + H*S,) complex, (1 + H*S,)
        centres = footprint_centres_complex(z, th)  # ((1 + H*S) * D, 2)
        first_point = self.obstacles.first_within(centres, FOOTPRINT_RADIUS)
        ends = slice(SUBSTEPS, None, SUBSTEPS)  # the last substep of every step
        poses = np.empty((HORIZON + 1, 3))
        poses[0] = pose
        poses[1:, 0] = z[ends].real
        poses[1:, 1] = z[ends].imag
        poses[1:, 2] = th[ends]
        collided = np.zeros(HORIZON, dtype=np.uint8)
        crash, hit = -1, HIT_NONE
        if first_point >= 0:
            hit = int(self._owner[self.obstacles.nearest(centres[first_point])])
            first = first_point // len(FOOTPRINT_OFFSETS)  # 0: start, 1 + k*S + j: substep j of k
            crash = max(0, (first - 1) // SUBSTEPS)
            collided[crash:] = 1
            last = max(first - 1, 0)  # the last collision-free substep (or the start)
            poses[crash + 1 :] = (z[last].real, z[last].imag, th[last])
        poses[:, 2] = wrap_angle(poses[:, 2])
        return RolloutResult(collided, poses, poses[-1].copy(), crash, hit, self.hit_kind(hit))

    def hit_kind(self, hit_index: int) -> str:
        """``"none"``, ``"wall"`` or the kind of object ``hit_index`` of this environment."""
        if hit_index == HIT_NONE:
            return "none"
        if hit_index == HIT_WALL:
            return "wall"
        return str(self.cfg["objects"][hit_index]["kind"])

    def view_matrix(self, pose: np.ndarray) -> tuple:
        """The front camera's view matrix at a car pose.

        Args:
            pose: (3,) ``(x, y, yaw)`` of the rear-axle midpoint.

        Returns:
            pybullet's 16-tuple (column-major 4x4) for ``getCameraImage``.
        """
        x, y, yaw = (float(v) for v in pose)
        c, s = math.cos(yaw), math.sin(yaw)
        cp, sp = math.cos(self._pitch), math.sin(self._pitch)
        eye = (x + CAMERA_OFFSET * c, y + CAMERA_OFFSET * s, CAMERA_HEIGHT)
        target = (eye[0] + c * cp, eye[1] + s * cp, eye[2] + sp)
        up = (-c * sp, -s * sp, cp)
        return p.computeViewMatrix(eye, target, up, physicsClientId=self.client)

    def render(self, pose: np.ndarray) -> np.ndarray:
        """The front camera's image at a pose.

        Args:
            pose: (3,) ``(x, y, yaw)``.

        Returns:
            uint8 (36, 64, 3) RGB.
        """
        h, w, _ = IMAGE_SHAPE
        out = p.getCameraImage(
            w,
            h,
            self.view_matrix(pose),
            self._proj,
            lightDirection=LIGHT_DIRECTION,
            shadow=0,
            lightAmbientCoeff=LIGHT_AMBIENT,
            lightDiffuseCoeff=LIGHT_DIFFUSE,
            lightSpecularCoeff=LIGHT_SPECULAR,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgba = np.asarray(out[2], dtype=np.uint8).reshape(h, w, 4)
        return np.ascontiguousarray(rgba[..., :3])

    def top_down(
        self, resolution: float = 0.05, trajectories: list[np.ndarray] | None = None
    ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """A plan view raster: obstacles dark, free space light, spawn area tinted.

        Args:
            resolution: Metres per pixel.
            trajectories: Optional list of (T, 3) pose arrays, drawn in red.

        Returns:
            ``(image uint8 (H, W, 3), extent (x0, x1, y0, y1))``; row 0 is the largest y
            (``imshow(img, extent=extent)`` shows it the right way up).
        """
        x0, y0, x1, y1 = self.obstacles.bounds
        xs = np.arange(x0, x1, resolution) + resolution / 2
        ys = np.arange(y1, y0, -resolution) - resolution / 2
        gx, gy = np.meshgrid(xs, ys)
        pts = np.stack([gx.ravel(), gy.ravel()], 1)
        d = self.obstacles.exact_distance(pts).reshape(gx.shape)
        img = np.full(gx.shape + (3,), 245, np.uint8)
        for rx0, ry0, rx1, ry1 in self._spawn:
            m = (gx >= rx0) & (gx <= rx1) & (gy >= ry0) & (gy <= ry1)
            img[m] = (225, 235, 250)
        img[d < 0] = (60, 60, 60)
        for traj in trajectories or []:
            t = np.asarray(traj).reshape(-1, 3)
            i = ((t[:, 0] - x0) / resolution).astype(int)
            j = ((y1 - t[:, 1]) / resolution).astype(int)
            ok = (i >= 0) & (i < img.shape[1]) & (j >= 0) & (j < img.shape[0])
            img[j[ok], i[ok]] = (220, 30, 30)
        return img, (x0, x1, y0, y1)

    # ------------------------------------------------------------------ cross-check
    def pybullet_distance(self, pose: np.ndarray, max_distance: float = 1.0) -> float:
        """Smallest distance between the footprint and any obstacle, queried from pybullet.

        Slow (one ``getClosestPoints`` per obstacle); for tests that cross-check the analytic
        collisions. The obstacles are 1 m tall collision boxes and cylinders, the car two
        cylinders (the footprint discs). Negative = penetration.

        Args:
            pose: (3,) pose.
            max_distance: Search radius (m); returns ``max_distance`` when nothing is nearer.

        Returns:
            The distance (m).
        """
        c = self.client
        if self._collision_bodies is None:
            self._collision_bodies = []
            for f in self.footprints:
                if isinstance(f, Box2D):
                    cs = p.createCollisionShape(
                        p.GEOM_BOX, halfExtents=[f.hx, f.hy, 0.5], physicsClientId=c
                    )
                    pos, yaw = [f.cx, f.cy, 0.5], f.yaw
                else:
                    cs = p.createCollisionShape(
                        p.GEOM_CYLINDER, radius=f.r, height=1.0, physicsClientId=c
                    )
                    pos, yaw = [f.cx, f.cy, 0.5], 0.0
                self._collision_bodies.append(
                    p.createMultiBody(
                        0, cs, -1, pos, p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c
                    )
                )
            n = len(FOOTPRINT_OFFSETS)
            cs = p.createCollisionShapeArray(
                [p.GEOM_CYLINDER] * n,
                radii=[FOOTPRINT_RADIUS] * n,
                lengths=[0.1] * n,
                collisionFramePositions=[[o, 0, 0] for o in FOOTPRINT_OFFSETS],
                physicsClientId=c,
            )
            self._car_body = p.createMultiBody(0, cs, -1, [0, 0, 0.5], physicsClientId=c)
        x, y, yaw = (float(v) for v in pose)
        p.resetBasePositionAndOrientation(
            self._car_body, [x, y, 0.5], p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c
        )
        best = max_distance
        for b in self._collision_bodies:
            for cp in p.getClosestPoints(self._car_body, b, max_distance, physicsClientId=c):
                best = min(best, cp[8])
        return best

    def analytic_distance(self, pose: np.ndarray) -> float:
        """Exact 2-D distance between the footprint and the nearest obstacle.

        Args:
            pose: (3,) ``(x, y, yaw)``.

        Returns:
            The distance in metres (negative when the footprint overlaps an obstacle).
        """
        centres = footprint_centres(np.asarray(pose, dtype=np.float64).reshape(1, 3))
        return float(self.obstacles.exact_distance(centres.reshape(-1, 2)).min() - FOOTPRINT_RADIUS)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Disconnect the pybullet client and delete the temporary texture/mesh files."""
        self._finalizer()

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cleanup(client: int, tmp: Path) -> None:
    try:
        p.disconnect(physicsClientId=client)
    except p.error:  # already disconnected
        pass
    shutil.rmtree(tmp, ignore_errors=True)


def crash_rates(spec: EnvSpec, motions: int = 2000, seed: int = 0, chained: bool = True) -> dict:
    """Crash rates of the random controller (no rendering).

    Actions are i.i.d. uniform in [-1, 1]; motions are chained (the next starts where the last
    ended) unless the last crashed, then a fresh free pose is sampled, as in the datasets.

    Args:
        spec: The environment.
        motions: Number of motions.
        seed: Seed of the generator.
        chained: False: a fresh free pose for every motion (another spawn rule, for comparison;
            the datasets chain).

    Returns:
        ``{"crash_rate_2s", "crash_rate_4s", "crash_share_2s", "motions", "seconds",
        "us_per_motion"}``: the fractions of motions with ``collided[CRASH_STEP_2S]`` and
        ``collided[-1]``, and per cause (``wall`` or an object kind) its share of the 2-s
        crashes.
    """
    if motions <= 0:
        raise ValueError(f"motions: must be positive, got {motions}")
    rng = np.random.default_rng(seed)
    c2 = c4 = 0
    by_kind: dict[str, int] = {}
    with World(spec) as w:
        pose = None
        t0 = time.perf_counter()
        for _ in range(motions):
            if pose is None:
                pose = w.sample_free_pose(rng)
            res = w.rollout(pose, rng.uniform(-1.0, 1.0, HORIZON))
            c2 += int(res.collided[CRASH_STEP_2S])
            c4 += int(res.collided[-1])
            if res.collided[CRASH_STEP_2S]:
                by_kind[res.hit_kind] = by_kind.get(res.hit_kind, 0) + 1
            pose = None if res.crash_step >= 0 or not chained else res.end_pose
        sec = time.perf_counter() - t0
    return {
        "crash_rate_2s": c2 / motions,
        "crash_rate_4s": c4 / motions,
        "crash_share_2s": {k: v / max(1, c2) for k, v in sorted(by_kind.items())},
        "motions": motions,
        "seconds": sec,
        "us_per_motion": 1e6 * sec / motions,
    }
