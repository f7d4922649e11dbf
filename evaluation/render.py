"""Offscreen pictures of hands, objects and grasps (MuJoCo's renderer).

Scenes get a backdrop (floor and sky gradient), a key light and a fill light, and a camera
framed on what is shown. The object is drawn translucent blue so the hand stays visible through
it; contact candidate points are small red spheres. On a machine without a display, set
``MUJOCO_GL=egl`` before MuJoCo is imported (the ``optigrasp`` command does this itself).
"""

from __future__ import annotations

import dataclasses
import pathlib

import mujoco
import numpy as np

from optigrasp.errors import RenderUnavailable
from optigrasp.mjcf import ROOT_JOINT

__all__ = ["RenderConfig", "SceneBuilder", "render_hand", "render_grasp", "render_grid", "save_png", "tile_images"]

OBJECT_RGBA = (0.25, 0.55, 0.95, 0.55)
CONTACT_RGBA = (0.95, 0.15, 0.1, 1.0)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Picture settings.

    Attributes:
        width, height: image size, pixels.
        azimuth, elevation: camera direction, degrees.
        margin: the camera distance is this factor times the framing distance of the scene.
    """

    width: int = 640
    height: int = 480
    azimuth: float = 135.0
    elevation: float = -25.0
    margin: float = 1.05


class SceneBuilder:
    """Builds a picture scene around a hand: backdrop, lights, optional object and markers."""

    def __init__(self, hand):
        self.hand = hand
        self.spec = hand.spec()
        spec = self.spec
        spec.visual.global_.offwidth = 1920
        spec.visual.global_.offheight = 1440
        spec.visual.quality.shadowsize = 4096
        spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
        spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
        spec.add_texture(
            name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
            rgb1=[0.92, 0.94, 0.97], rgb2=[0.55, 0.62, 0.72], width=256, height=256,
        )
        spec.add_texture(
            name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
            rgb1=[0.82, 0.83, 0.85], rgb2=[0.74, 0.75, 0.78], width=512, height=512,
        )
        spec.add_material(name="floor", textures=["", "grid"], texrepeat=[8, 8], reflectance=0.05)
        self._hide_duplicate_collision_geoms()
        self.markers: list[np.ndarray] = []

    def _hide_duplicate_collision_geoms(self) -> None:
        # A colliding primitive on a body that also has a visual mesh is a stand-in for that
        # mesh; drawing both looks like boxes glued onto the hand.
        for body in self.spec.bodies:
            geoms = list(body.geoms)
            has_visual = any(g.contype == 0 and g.conaffinity == 0 for g in geoms)
            for g in geoms:
                if has_visual and (g.contype or g.conaffinity) and g.type != mujoco.mjtGeom.mjGEOM_MESH:
                    g.group = 3

    def add_object_mesh(self, vertices: np.ndarray, faces: np.ndarray, pos=(0, 0, 0), quat=(1, 0, 0, 0), rgba=OBJECT_RGBA) -> None:
        """A non-colliding object mesh at pose (pos, wxyz quat) in the world (object) frame."""
        self.spec.add_mesh(name="object_mesh", uservert=np.asarray(vertices, float).ravel(), userface=np.asarray(faces, int).ravel())
        body = self.spec.worldbody.add_body(name="object_render", pos=list(pos), quat=list(quat))
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_mesh", rgba=list(rgba), contype=0, conaffinity=0, group=0)

    def add_markers(self, points: np.ndarray, radius: float = 0.0025, rgba=CONTACT_RGBA) -> None:
        """Small spheres at world points (drawn only, no collision)."""
        for p in np.asarray(points, dtype=float).reshape(-1, 3):
            self.spec.worldbody.add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0], pos=list(p), rgba=list(rgba), contype=0, conaffinity=0
            )

    def compile(self, floor_z: float):
        spec = self.spec
        spec.worldbody.add_geom(
            type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], pos=[0, 0, floor_z], material="floor", contype=0, conaffinity=0
        )
        spec.worldbody.add_light(pos=[0.3, -0.3, floor_z + 1.0], dir=[-0.3, 0.3, -1.0], diffuse=[0.7, 0.7, 0.7], castshadow=True)
        spec.worldbody.add_light(pos=[-0.4, 0.2, floor_z + 0.8], dir=[0.4, -0.2, -0.8], diffuse=[0.25, 0.25, 0.3], castshadow=False)
        return spec.compile()


def _renderer(model, width, height):
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as e:  # the GL backend raises FatalError / RuntimeError variants
        raise RenderUnavailable(
            f"no OpenGL context for offscreen rendering ({e}); on a machine without a display set "
            "MUJOCO_GL=egl (or osmesa) before Python imports mujoco"
        ) from None


def frame_camera(model, data, config: RenderConfig, focus_geoms: np.ndarray) -> mujoco.MjvCamera:
    """A free camera at (azimuth, elevation) whose view holds the bounding spheres of ``focus_geoms``.

    With forward f, right r and up u of the camera and a point at offset o from the look-at
    point, the point is in view when |o·r| ≤ (d + o·f)·tan(fovx/2) and likewise for u; d is the
    smallest distance that satisfies every geom's sphere, times ``margin``.
    """
    centres = data.geom_xpos[focus_geoms]
    radii = model.geom_rbound[focus_geoms]
    lookat = ((centres - radii[:, None]).min(0) + (centres + radii[:, None]).max(0)) / 2
    az, el = np.radians(config.azimuth), np.radians(config.elevation)
    f = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    tan_y = np.tan(np.radians(model.vis.global_.fovy) / 2)
    tan_x = tan_y * config.width / config.height
    o = centres - lookat
    depth = o @ f
    need = np.maximum((np.abs(o @ r) + radii) / tan_x, (np.abs(o @ u) + radii) / tan_y) - depth + radii
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance = config.margin * float(need.max())
    cam.azimuth, cam.elevation = config.azimuth, config.elevation
    return cam


def render_frame(model, data, config: RenderConfig, focus_geoms: np.ndarray) -> np.ndarray:
    """RGB image (H, W, 3) uint8 with the camera framed on ``focus_geoms``."""
    cam = frame_camera(model, data, config, focus_geoms)
    renderer = _renderer(model, config.width, config.height)
    try:
        renderer.update_scene(data, camera=cam)
        return renderer.render().copy()
    finally:
        renderer.close()


def _hand_qpos(hand, model, wrist_pos, wrist_quat, joints):
    data = mujoco.MjData(model)
    adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, ROOT_JOINT)]
    data.qpos[adr : adr + 3] = wrist_pos
    data.qpos[adr + 3 : adr + 7] = wrist_quat
    for name, value in zip(hand.joint_names, joints):
        data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]] = value
    mujoco.mj_forward(model, data)
    return data


def render_hand(hand, wrist_pos, wrist_quat, joints, config: RenderConfig | None = None, show_contacts: bool = True) -> np.ndarray:
    """Picture (H, W, 3) uint8 of ``hand`` at a pose, contact candidate points marked."""
    config = config or RenderConfig()
    t, q, th = hand.check_grasp(wrist_pos, wrist_quat, joints)
    builder = SceneBuilder(hand)
    if show_contacts:
        builder.add_markers(hand.contact_points(t, q, th))
    lowest = min(float((T[:3, 3])[2]) for T in hand.geom_poses(t, q, th)) - 0.05
    model = builder.compile(floor_z=lowest)
    data = _hand_qpos(hand, model, t, q, th)
    focus = np.array([g for g in range(model.ngeom) if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE and model.geom_group[g] < 3])
    return render_frame(model, data, config, focus)


def render_grasp(hand, obj, grasps, index: int, config: RenderConfig | None = None, contact_distance: float = 0.002) -> np.ndarray:
    """Picture of grasp ``index`` of ``grasps`` on ``obj`` (ObjectGeometry): the object
    translucent blue, the hand at its grasp posture, hand–object contacts (within
    ``contact_distance`` m, found by MuJoCo on the convex pieces) as red spheres."""
    from optigrasp.evaluation.judge import JudgeConfig
    from optigrasp.evaluation.scene import GraspScene

    config = config or RenderConfig()
    t, q, th = grasps.wrist_pos[index], grasps.wrist_quat[index], grasps.joints[index]
    scene = GraspScene(hand, obj, JudgeConfig(), gravity=False, object_margin=contact_distance)
    scene.reset(t, q, th)
    contacts = [c[2] for c in scene.hand_object_contacts() if c[1] < contact_distance]
    builder = SceneBuilder(hand)
    if obj.mesh is not None:
        builder.add_object_mesh(obj.mesh.vertices, obj.mesh.faces)
    else:
        for i, piece in enumerate(obj.pieces):
            builder.spec.add_mesh(name=f"piece_{i}", uservert=piece.vertices.ravel())
            builder.spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"piece_{i}", rgba=list(OBJECT_RGBA), contype=0, conaffinity=0)
    if contacts:
        builder.add_markers(np.array(contacts), radius=0.003)
    lowest = min(float(obj.bounds[0][2]), min(float(T[2, 3]) for T in hand.geom_poses(t, q, th))) - 0.05
    model = builder.compile(floor_z=lowest)
    data = _hand_qpos(hand, model, t, q, th)
    focus = np.array([g for g in range(model.ngeom) if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE and model.geom_group[g] < 3])
    return render_frame(model, data, config, focus)


def render_grid(hand, obj, grasps, n: int, columns: int, width: int, height: int) -> np.ndarray:
    """The first ``n`` grasps of ``grasps`` on ``obj`` in a grid of ``columns`` that fills
    ``width`` × ``height`` pixels (each picture as :func:`render_grasp` draws it)."""
    n = min(n, len(grasps))
    columns = min(columns, n)
    cfg = RenderConfig(width=width // columns, height=height // -(-n // columns))
    return tile_images([render_grasp(hand, obj, grasps, i, cfg) for i in range(n)], columns=columns)


def tile_images(images: list[np.ndarray], columns: int) -> np.ndarray:
    """One image of equally sized images in a grid, row by row (empty cells white)."""
    h, w, c = images[0].shape
    rows = -(-len(images) // columns)
    out = np.full((rows * h, columns * w, c), 255, dtype=np.uint8)
    for i, img in enumerate(images):
        r, k = divmod(i, columns)
        out[r * h : (r + 1) * h, k * w : (k + 1) * w] = img
    return out


def save_png(image: np.ndarray, path: str | pathlib.Path) -> pathlib.Path:
    """Write an (H, W, 3) uint8 image as PNG."""
    from PIL import Image

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path)
    return path
