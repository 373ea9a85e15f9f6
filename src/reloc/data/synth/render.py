"""Headless OpenGL renderer (moderngl on EGL): linear radiance, metric depth and normals.

Conventions. Poses are camera-to-world 4x4 matrices with OpenCV camera axes (x right, y down,
z forward). OpenGL's eye space has y up and looks down -z, so the view matrix is
``diag(1, -1, -1, 1) @ inv(T_cw)``. The projection is built from the pinhole intrinsics so that
the centre of pixel ``(u, v)`` (column u, row v from the top, integer coordinates at pixel
centres as in OpenCV) images exactly the rays ``K⁻¹ (u, v, 1)``; OpenGL's bottom-up readback is
flipped to top-down rows.

Outputs per frame (``RenderOutput``): linear RGB radiance (float32), depth ``z`` in the camera
frame (float32 metres, written by the fragment shader into a float attachment, so it is exact,
``0`` where nothing was hit) and the cosine of the incidence angle between the viewing ray and
the surface normal (the normal from screen-space derivatives of the interpolated position:
exact for the flat triangles drawn here).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import moderngl
import numpy as np

from reloc.data.synth.scene import Geometry, Lighting, Material, Scene

__all__ = ["EGL_HELP", "RenderOutput", "Renderer", "create_egl_context", "projection_from_K", "view_from_pose"]

log = logging.getLogger(__name__)

EGL_HELP = (
    "could not create a headless OpenGL context (moderngl, EGL backend) for rendering the benchmark. "
    "Install the Debian/Ubuntu packages libegl1, libegl-mesa0 and libgl1-mesa-dri "
    "(apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) for Mesa's software EGL, or a GPU driver with EGL"
)

MAX_LIGHTS = 8

_VERTEX = """
#version 330
uniform mat4 u_view;   // world -> OpenGL eye
uniform mat4 u_proj;
in vec3 in_pos;
in vec2 in_uv;
in vec3 in_tint;
out vec3 v_world;
out vec3 v_eye;
out vec2 v_uv;
out vec3 v_tint;
void main() {
    vec4 eye = u_view * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_eye = eye.xyz;
    v_uv = in_uv;
    v_tint = in_tint;
    gl_Position = u_proj * eye;
}
"""

_FRAGMENT = """
#version 330
uniform sampler2D u_tex;      // sRGB texture: sampling returns linear albedo
uniform bool u_lit;
uniform vec3 u_cam_pos;       // world
uniform vec3 u_up;            // world
uniform vec3 u_ambient;
uniform float u_sky;
uniform float u_soft;
uniform int u_nlights;
uniform vec3 u_light_pos[8];
uniform vec3 u_light_rgb[8];
in vec3 v_world;
in vec3 v_eye;
in vec2 v_uv;
in vec3 v_tint;
layout(location = 0) out vec4 f_radiance;
layout(location = 1) out vec2 f_geom;     // (z along the optical axis, cos incidence)
void main() {
    vec3 albedo = texture(u_tex, v_uv).rgb * v_tint;
    vec3 ne = cross(dFdx(v_eye), dFdy(v_eye));
    float len_e = length(ne);
    ne = len_e > 1e-20 ? ne / len_e : normalize(-v_eye);
    if (dot(ne, v_eye) > 0.0) ne = -ne;          // face the camera (double-sided surfaces)
    vec3 radiance = albedo;
    if (u_lit) {
        vec3 nw = cross(dFdx(v_world), dFdy(v_world));
        float len_w = length(nw);
        nw = len_w > 1e-20 ? nw / len_w : normalize(u_cam_pos - v_world);
        if (dot(nw, u_cam_pos - v_world) < 0.0) nw = -nw;
        vec3 e = u_ambient + vec3(u_sky * (0.5 + 0.5 * dot(nw, u_up)));
        for (int i = 0; i < u_nlights; ++i) {
            vec3 d = u_light_pos[i] - v_world;
            float r2 = dot(d, d);
            e += u_light_rgb[i] * max(dot(nw, d) * inversesqrt(r2), 0.0) / (r2 + u_soft);
        }
        radiance = albedo * e;
    }
    f_radiance = vec4(radiance, 1.0);
    f_geom = vec2(-v_eye.z, clamp(-dot(ne, normalize(v_eye)), 0.0, 1.0));
}
"""

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def create_egl_context():
    """A standalone moderngl context on EGL; a ``RuntimeError`` with install hints if impossible."""
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl")
    except Exception as e:  # moderngl raises plain Exception subclasses from glcontext
        raise RuntimeError(f"{EGL_HELP}; the EGL error was: {e}") from e
    if ctx.version_code < 330:
        ctx.release()
        raise RuntimeError(f"{EGL_HELP}; the EGL context offers OpenGL {ctx.version_code}, 3.3 is needed")
    return ctx


def projection_from_K(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL projection (eye → clip) reproducing pinhole ``K`` on a ``width × height`` viewport.

    With rows flipped after readback, pixel ``(u, v)`` has window coordinates
    ``(u + 0.5, height - v - 0.5)``; solving ``u = fx·X/Z + cx``, ``v = fy·Y/Z + cy`` (OpenCV
    camera, ``X = x_e, Y = -y_e, Z = -z_e``) for clip coordinates gives this matrix.
    """
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    return np.array([
        [2 * fx / width, -2 * s / width, 1 - 2 * (cx + 0.5) / width, 0.0],
        [0.0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def view_from_pose(T_wc: np.ndarray) -> np.ndarray:
    """World → OpenGL eye matrix for a camera-to-world pose with OpenCV camera axes."""
    T_wc = np.asarray(T_wc, np.float64)
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    T_cw = np.eye(4)
    T_cw[:3, :3] = R.T
    T_cw[:3, 3] = -R.T @ t
    return _CV_TO_GL @ T_cw


@dataclass
class RenderOutput:
    """One rendered view, rows top-down."""

    radiance: np.ndarray  # (H, W, 3) float32, linear RGB
    depth: np.ndarray  # (H, W) float32, camera-frame z in metres, 0 = no surface
    cos_incidence: np.ndarray  # (H, W) float32, |cos| of the angle between ray and surface normal


class _Drawable:
    def __init__(self, ctx, prog, geom: Geometry, texture, dynamic: bool = False):
        self.material = geom.material
        self.texture = texture
        self.vbo = ctx.buffer(geom.vertex_data().tobytes(), dynamic=dynamic)
        self.ibo = ctx.buffer(np.ascontiguousarray(geom.faces, np.uint32).tobytes(), dynamic=dynamic)
        self.vao = ctx.vertex_array(prog, [(self.vbo, "3f 2f 3f", "in_pos", "in_uv", "in_tint")], self.ibo, index_element_size=4)
        self.n_vertices, self.n_faces = len(geom.positions), len(geom.faces)

    def update(self, geom: Geometry) -> bool:
        """Rewrite the buffers in place when the topology is unchanged; ``False`` otherwise."""
        if len(geom.positions) != self.n_vertices or len(geom.faces) != self.n_faces:
            return False
        self.vbo.write(geom.vertex_data().tobytes())
        return True

    def release(self) -> None:
        for obj in (self.vao, self.vbo, self.ibo):
            obj.release()


class Renderer:
    """Renders :class:`Scene` objects at one resolution and intrinsics; one EGL context, reused.

    Textures are mip-mapped (trilinear); ``anisotropy > 1`` sharpens floors seen at grazing
    angles but costs about 5x the rendering time on Mesa's llvmpipe. Use as a context manager,
    or call :meth:`close`.
    """

    def __init__(self, width: int, height: int, K, near: float = 0.02, far: float = 100.0, anisotropy: float = 1.0):
        self.width, self.height = int(width), int(height)
        self.anisotropy = float(anisotropy)
        self.K = np.asarray(K, np.float64)
        self.near, self.far = float(near), float(far)
        ctx = self.ctx = create_egl_context()
        try:
            self.prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
            size = (self.width, self.height)
            self._color = ctx.texture(size, 4, dtype="f4")
            self._geom = ctx.texture(size, 2, dtype="f4")
            self._depth = ctx.depth_renderbuffer(size)
            self.fbo = ctx.framebuffer(color_attachments=[self._color, self._geom], depth_attachment=self._depth)
        except Exception:
            ctx.release()
            self.ctx = None
            raise
        self._set("u_proj", projection_from_K(self.K, self.width, self.height, self.near, self.far).T.astype("f4"))
        self._textures: dict[int, tuple[Material, object]] = {}  # id → (material kept alive, texture)
        self._static: list[_Drawable] = []
        self._dynamic: _Drawable | None = None
        self.scene: Scene | None = None
        self.info = {"backend": "moderngl-egl", "moderngl": moderngl.__version__,
                     **{key: ctx.info.get(key) for key in ("GL_RENDERER", "GL_VERSION", "GL_VENDOR")}}
        log.debug("renderer: %s (%s), %dx%d", self.info["GL_RENDERER"], self.info["GL_VERSION"], self.width, self.height)

    # -- resources --------------------------------------------------------------------------
    def _texture(self, mat: Material):
        entry = self._textures.get(id(mat))
        if entry is None:
            img = np.ascontiguousarray(np.asarray(mat.image, np.uint8)[::-1])  # GL rows go bottom-up
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"material {mat.name!r}: expected an (H, W, 3) uint8 image, got {img.shape}")
            rgba = np.concatenate([img, np.full(img.shape[:2] + (1,), 255, np.uint8)], 2)
            tex = self.ctx.texture((img.shape[1], img.shape[0]), 4, rgba.tobytes(), internal_format=0x8C43)  # GL_SRGB8_ALPHA8
            tex.build_mipmaps()
            tex.repeat_x = tex.repeat_y = bool(mat.repeat)
            tex.anisotropy = min(self.anisotropy, self.ctx.max_anisotropy)
            entry = self._textures[id(mat)] = (mat, tex)
        return entry[1]

    def set_scene(self, scene: Scene) -> None:
        """Upload a scene's geometry and textures (replacing the previous scene)."""
        for d in self._static:
            d.release()
        self._static = [_Drawable(self.ctx, self.prog, g, self._texture(g.material)) for g in scene.geometries if len(g.faces)]
        self.scene = scene
        light: Lighting = scene.lighting
        if len(light.lights) > MAX_LIGHTS:
            raise ValueError(f"scene {scene.name!r} has {len(light.lights)} lights; the renderer supports {MAX_LIGHTS}")
        self._set("u_ambient", tuple(float(v) for v in light.ambient))
        self._set("u_sky", float(light.sky))
        self._set("u_soft", float(light.softening))
        self._set("u_up", tuple(float(v) for v in scene.up))
        self._set("u_nlights", len(light.lights))
        pos = np.zeros((MAX_LIGHTS, 3), "f4")
        rgb = np.zeros((MAX_LIGHTS, 3), "f4")
        for i, lt in enumerate(light.lights):
            pos[i], rgb[i] = lt.position, lt.rgb
        self._set("u_light_pos", pos)
        self._set("u_light_rgb", rgb)

    def _set(self, name: str, value) -> None:
        """Set a uniform if the compiled program kept it (unused uniforms are optimised away)."""
        if name not in self.prog:
            return
        if isinstance(value, np.ndarray):
            self.prog[name].write(np.ascontiguousarray(value, "f4").tobytes())
        else:
            self.prog[name].value = value

    # -- rendering --------------------------------------------------------------------------
    def render(self, T_wc: np.ndarray, dynamic: Geometry | None = None) -> RenderOutput:
        """Render the scene (plus optional moving ``dynamic`` geometry) from camera-to-world ``T_wc``."""
        if self.scene is None:
            raise RuntimeError("Renderer.render: call set_scene() first")
        ctx, prog = self.ctx, self.prog
        self.fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.enable(moderngl.DEPTH_TEST)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self._set("u_view", view_from_pose(T_wc).T.astype("f4"))
        self._set("u_cam_pos", tuple(float(v) for v in np.asarray(T_wc)[:3, 3]))
        draws = list(self._static)
        if dynamic is not None and len(dynamic.faces):
            same = self._dynamic is not None and self._dynamic.material is dynamic.material
            if not same or not self._dynamic.update(dynamic):
                if self._dynamic is not None:
                    self._dynamic.release()
                self._dynamic = _Drawable(ctx, prog, dynamic, self._texture(dynamic.material), dynamic=True)
            draws.append(self._dynamic)
        self._set("u_tex", 0)
        for d in draws:
            self._set("u_lit", bool(d.material.lit))
            d.texture.use(location=0)
            d.vao.render()
        rad, geo = (np.frombuffer(self.fbo.read(attachment=i, components=n, dtype="f4"), np.float32)
                    .reshape(self.height, self.width, n)[::-1] for i, n in ((0, 4), (1, 2)))  # rows top-down
        return RenderOutput(*(np.ascontiguousarray(a) for a in (rad[..., :3], geo[..., 0], geo[..., 1])))

    # -- lifetime ---------------------------------------------------------------------------
    def close(self) -> None:
        if getattr(self, "ctx", None) is None:
            return
        for d in self._static:
            d.release()
        if self._dynamic is not None:
            self._dynamic.release()
        for _, t in self._textures.values():
            t.release()
        self.fbo.release()
        self.ctx.release()
        self.ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
