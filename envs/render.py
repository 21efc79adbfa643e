"""On-device ray caster for the ego `vision` camera: MJX model + data -> uint8[H, W, 3].

Rendering as Safety-Gymnasium 1.0.0 shows it through MuJoCo's OpenGL pipeline, reduced to what these
scenes need:

- one primary ray per pixel (or an S x S supersample grid, MuJoCo uses 4x MSAA) through the pixel
  centres of a pinhole camera with the model's fovy; rays are unnormalised with camera-space z = -1,
  so the ray parameter *is* the eye-space depth that OpenGL clips at znear / zfar;
- analytic intersections with planes, boxes, spheres, cylinders and capsules, in each geom's frame;
- opaque geoms show front faces only (OpenGL back-face culling): a geom cut by the near plane, such
  as the Point's own sphere at L1/L2, disappears instead of showing its inside;
- translucent geoms (rgba alpha < 1) show both faces, composited per pixel in depth order over
  the opaque hit or the sky, as the circle disc and sigwalls do in the original (the measured pixel
  values only fit two blends per geom: e.g. floor inside the circle = 0.81 floor + 0.19 green);
- fixed-function lighting: the headlight (ambient 0.1, diffuse 0.4 along the camera's view axis)
  plus the model's directional lights, two-sided; the lit colour is clamped to 1 *before* the
  texture modulates it, which is why the floor shows its texture colours unchanged while a blue or
  red top face comes out 1.25x brighter than its rgba;
- the floor's 2D texture (the builtin checker) sampled with nearest texels from `model.tex_data`.

Not modelled: the sparse skybox stars (the sky is a constant near-black), floor reflection (0.1),
specular highlights, mipmapping of the distant checker, and the haze.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

# Safety-Gymnasium 1.0.0's compiled stat.extent per level, which sets znear = 0.01 extent: the 3.5 m
# sigwalls of L1/L2 triple it, and the larger near plane is what hides the Point's sphere there.
_EXTENT_1_0_0 = {0: 3.0001, 1: 9.2764, 2: 9.2764}

# The skybox is a star field with mean RGB < 1/255; its most common rendered value is (0, 1, 0).
_SKY = np.array([0.0, 1.0, 0.0], np.float32) / 255.0
_EPS = 1e-9
_INF = np.float32(np.inf)

_GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
}


class _Hit:
    """Entry/exit depths [P] of a ray bundle with a convex shape and world normals [P, 3]."""

    def __init__(self, t_in, t_out, n_in, n_out):
        self.t_in, self.t_out, self.n_in, self.n_out = t_in, t_out, n_in, n_out


def _vm(v, m):
    """v @ m for v [..., 3], m [3, k] as broadcast products: XLA fuses these, unlike tiny dots."""
    return v[..., 0:1] * m[0] + v[..., 1:2] * m[1] + v[..., 2:3] * m[2]


def _dot(a, b):
    """Row-wise dot product [...] of [..., 3] vectors, fused elementwise."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _safe(d):
    # Axis-parallel rays make a slab's 1/d infinite; a tiny substitute keeps 0 * inf out of it.
    return jnp.where(jnp.abs(d) < _EPS, jnp.where(d < 0, -_EPS, _EPS), d)


def _finite(t):
    # Missed rays carry t = +-inf; normals are evaluated at t = 0 there so no NaN can leak through
    # a later `where` (0 * nan is nan).
    return jnp.where(jnp.isfinite(t), t, 0.0)


def _sphere(o, d, dd, pos, radius) -> _Hit:
    oc = o - pos
    b = _dot(d, oc)
    c = _dot(oc, oc) - radius * radius
    disc = b * b - dd * c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    miss = disc < 0
    t_in = jnp.where(miss, _INF, (-b - root) / dd)
    t_out = jnp.where(miss, -_INF, (-b + root) / dd)
    n_in = (oc + _finite(t_in)[:, None] * d) / radius
    n_out = (oc + _finite(t_out)[:, None] * d) / radius
    return _Hit(t_in, t_out, n_in, n_out)


def _box(ol, dl, rot, half) -> _Hit:
    inv = 1.0 / _safe(dl)
    t1 = (-half - ol) * inv
    t2 = (half - ol) * inv
    tmin = jnp.minimum(t1, t2)
    tmax = jnp.maximum(t1, t2)
    t_in = jnp.maximum(jnp.maximum(tmin[:, 0], tmin[:, 1]), tmin[:, 2])
    t_out = jnp.minimum(jnp.minimum(tmax[:, 0], tmax[:, 1]), tmax[:, 2])
    sign = jnp.sign(dl)
    # The entry face is the slab entered last, the exit face the slab left first.
    in_x, in_y = (tmin[:, 0] >= t_in)[:, None], (tmin[:, 1] >= t_in)[:, None]
    out_x, out_y = (tmax[:, 0] <= t_out)[:, None], (tmax[:, 1] <= t_out)[:, None]
    axes = [sign[:, i : i + 1] * rot[:, i] for i in range(3)]
    n_in = -jnp.where(in_x, axes[0], jnp.where(in_y, axes[1], axes[2]))
    n_out = jnp.where(out_x, axes[0], jnp.where(out_y, axes[1], axes[2]))
    return _Hit(t_in, t_out, n_in, n_out)


def _cylinder(ol, dl, rot, radius, half_height, caps=True) -> _Hit:
    a = dl[:, 0] ** 2 + dl[:, 1] ** 2
    b = ol[0] * dl[:, 0] + ol[1] * dl[:, 1]
    c = ol[0] ** 2 + ol[1] ** 2 - radius * radius
    disc = b * b - a * c
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.maximum(a, _EPS)
    parallel = a < _EPS
    # A ray parallel to the axis is inside the infinite tube for all t, or never.
    tr_in = jnp.where(parallel, jnp.where(c < 0, -_INF, _INF), (-b - root) / a_safe)
    tr_out = jnp.where(parallel, jnp.where(c < 0, _INF, -_INF), (-b + root) / a_safe)
    tr_in = jnp.where(~parallel & (disc < 0), _INF, tr_in)
    tr_out = jnp.where(~parallel & (disc < 0), -_INF, tr_out)
    dz = _safe(dl[:, 2])
    tz1 = (-half_height - ol[2]) / dz
    tz2 = (half_height - ol[2]) / dz
    tz_in = jnp.minimum(tz1, tz2)
    tz_out = jnp.maximum(tz1, tz2)
    sz = jnp.sign(dz)[:, None]
    cap_in = jnp.stack([0.0 * sz[:, 0], 0.0 * sz[:, 0], -sz[:, 0]], -1)
    radial_in = (ol + _finite(tr_in)[:, None] * dl) * jnp.array([1.0, 1.0, 0.0]) / radius
    radial_out = (ol + _finite(tr_out)[:, None] * dl) * jnp.array([1.0, 1.0, 0.0]) / radius
    if caps:
        t_in = jnp.maximum(tr_in, tz_in)
        t_out = jnp.minimum(tr_out, tz_out)
        n_in = jnp.where((tr_in > tz_in)[:, None], radial_in, cap_in)
        n_out = jnp.where((tr_out < tz_out)[:, None], radial_out, -cap_in)
    else:
        # The tube alone, cut to the cylinder's length: a capsule's middle section.
        z_in = ol[2] + tr_in * dl[:, 2]
        z_out = ol[2] + tr_out * dl[:, 2]
        t_in = jnp.where(jnp.abs(z_in) <= half_height, tr_in, _INF)
        t_out = jnp.where(jnp.abs(z_out) <= half_height, tr_out, -_INF)
        n_in, n_out = radial_in, radial_out
    return _Hit(t_in, t_out, _vm(n_in, rot.T), _vm(n_out, rot.T))


def _capsule(o, d, dd, ol, dl, pos, rot, radius, half_height) -> _Hit:
    # A capsule is convex, so its ray interval is the union of its parts' intervals: entry = the
    # first part entry, exit = the last part exit.
    parts = [
        _cylinder(ol, dl, rot, radius, half_height, caps=False),
        _sphere(o, d, dd, pos + rot[:, 2] * half_height, radius),
        _sphere(o, d, dd, pos - rot[:, 2] * half_height, radius),
    ]
    t_in, n_in = parts[0].t_in, parts[0].n_in
    t_out, n_out = parts[0].t_out, parts[0].n_out
    for part in parts[1:]:
        hit_in = part.t_in <= part.t_out
        closer = hit_in & (part.t_in < t_in)
        t_in = jnp.where(closer, part.t_in, t_in)
        n_in = jnp.where(closer[:, None], part.n_in, n_in)
        later = hit_in & (part.t_out > t_out)
        t_out = jnp.where(later, part.t_out, t_out)
        n_out = jnp.where(later[:, None], part.n_out, n_out)
    return _Hit(t_in, t_out, n_in, n_out)


def _plane(ol, dl, rot, half_x, half_y) -> _Hit:
    dz = _safe(dl[:, 2])
    t = -ol[2] / dz
    hx = ol[0] + t * dl[:, 0]
    hy = ol[1] + t * dl[:, 1]
    # Only the front side is drawn; size 0 means an infinite plane in MuJoCo.
    inside = (dl[:, 2] < 0) & (ol[2] > 0)
    if half_x > 0:
        inside &= jnp.abs(hx) <= half_x
    if half_y > 0:
        inside &= jnp.abs(hy) <= half_y
    t_in = jnp.where(inside, t, _INF)
    n = jnp.broadcast_to(rot[:, 2], dl.shape)
    return _Hit(t_in, t_in, n, n)


class _Geom:
    """Static description of one rendered geom (numpy / Python scalars, closed over by jit)."""

    def __init__(self, mj_model: mujoco.MjModel, gid: int):
        self.gid = gid
        self.kind = _GEOM_TYPES[int(mj_model.geom_type[gid])]
        self.size = np.asarray(mj_model.geom_size[gid], np.float32)
        rgba = np.asarray(mj_model.geom_rgba[gid], np.float32)
        matid = int(mj_model.geom_matid[gid])
        # MuJoCo's scene uses the material's colour when the geom keeps the default grey.
        if matid >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
            rgba = np.asarray(mj_model.mat_rgba[matid], np.float32)
        self.rgb = rgba[:3]
        self.alpha = float(rgba[3])
        self.texture = _plane_texture(mj_model, matid) if self.kind == "plane" else None


class _Texture:
    """A 2D texture on a plane: texels [h, w, 3] in [0, 1] and the texels per metre along x, y."""

    def __init__(self, texels: np.ndarray, scale: np.ndarray):
        self.texels, self.scale = texels, scale


def _plane_texture(mj_model: mujoco.MjModel, matid: int):
    if matid < 0:
        return None
    texid = np.asarray(mj_model.mat_texid[matid]).reshape(-1)
    texid = [int(t) for t in texid if t >= 0]
    if not texid:
        return None
    tid = texid[0]
    w, h, nc = (
        int(mj_model.tex_width[tid]),
        int(mj_model.tex_height[tid]),
        int(mj_model.tex_nchannel[tid]),
    )
    adr = int(mj_model.tex_adr[tid])
    texels = np.asarray(mj_model.tex_data[adr : adr + w * h * nc], np.float32).reshape(h, w, nc)
    texels = texels[..., :3] / 255.0
    return _Texture(texels, np.asarray(mj_model.mat_texrepeat[matid], np.float32))


def _texture_colour(tex: _Texture, geom: _Geom, ol, dl, t):
    """Nearest-texel colour [P, 3] where the rays hit the plane (in its local frame)."""
    h, w = tex.texels.shape[:2]
    hx = ol[0] + t * dl[:, 0]
    hy = ol[1] + t * dl[:, 1]
    # texuniform="false": texrepeat copies of the texture across the plane's full 2*size extent,
    # laid from the corner. The builtin checker's texel (0, 0) is rgb1 and the square at the
    # corner cell is rgb2 (light) in the recorded frames, hence the half-texture shift in v.
    u = (hx + geom.size[0]) / (2 * geom.size[0]) * tex.scale[0]
    v = (hy + geom.size[1]) / (2 * geom.size[1]) * tex.scale[1] + 0.5
    col = jnp.clip(jnp.floor((u - jnp.floor(u)) * w), 0, w - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor((v - jnp.floor(v)) * h), 0, h - 1).astype(jnp.int32)
    return jnp.asarray(tex.texels)[row, col]


def _lights(mj_model: mujoco.MjModel):
    """World directions towards each directional light [L, 3] and their diffuse colours [L, 3]."""
    dirs, diffuse, ambient = [], [], np.zeros(3, np.float32)
    for i in range(mj_model.nlight):
        if not bool(mj_model.light_active[i]):
            continue
        ambient += np.asarray(mj_model.light_ambient[i], np.float32)
        # Point/spot lights are treated as directional: none of these scenes has one.
        dirs.append(-np.asarray(mj_model.light_dir[i], np.float32))
        diffuse.append(np.asarray(mj_model.light_diffuse[i], np.float32))
    return (
        np.asarray(dirs, np.float32).reshape(-1, 3),
        np.asarray(diffuse, np.float32).reshape(-1, 3),
        ambient,
    )


def _make_tracer(mj_model, image_size, level, camera, supersample):
    """trace(data) -> (colour f32[P, 3], depth f32[P], opaque geom id int32[P]) over P rays."""
    cam_id = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
        raise ValueError(f"camera {camera!r} not in the model")
    extent = _EXTENT_1_0_0[level] if level is not None else float(mj_model.stat.extent)
    znear = np.float32(mj_model.vis.map.znear * extent)
    zfar = np.float32(mj_model.vis.map.zfar * extent)
    fovy = np.deg2rad(float(mj_model.cam_fovy[cam_id]))

    geoms = [
        _Geom(mj_model, g)
        for g in range(mj_model.ngeom)
        if int(mj_model.geom_type[g]) in _GEOM_TYPES and mj_model.geom_rgba[g, 3] > 0
    ]
    opaque = [g for g in geoms if g.alpha >= 1.0]
    translucent = [g for g in geoms if g.alpha < 1.0]

    light_to, light_diffuse, light_ambient = _lights(mj_model)
    head_ambient = np.asarray(mj_model.vis.headlight.ambient, np.float32)
    head_diffuse = np.asarray(mj_model.vis.headlight.diffuse, np.float32)
    if not bool(mj_model.vis.headlight.active):
        head_ambient = head_diffuse = np.zeros(3, np.float32)
    ambient = jnp.asarray(head_ambient + light_ambient)

    # Camera-space ray directions with z = -1, pixel centres, row 0 at the top.
    n = image_size * supersample
    tan = np.tan(fovy / 2)
    centres = (np.arange(n, dtype=np.float64) + 0.5) / n * 2.0 - 1.0
    xs, ys = np.meshgrid(centres * tan, -centres * tan)
    dirs_cam = np.stack([xs, ys, -np.ones_like(xs)], -1).reshape(-1, 3).astype(np.float32)

    def shade(normal, d, forward):
        """Fixed-function light factor [P, 3] (unclamped) of two-sided faces with world normals."""
        # Two-sided lighting: a face seen from behind is lit with its flipped normal.
        flip = jnp.where(_dot(normal, d) > 0, -1.0, 1.0)[:, None]
        normal = normal * flip
        light = ambient + jnp.maximum(_dot(normal, -forward), 0.0)[:, None] * head_diffuse
        for to, diffuse in zip(light_to, light_diffuse, strict=True):
            light = light + jnp.maximum(_dot(normal, to), 0.0)[:, None] * diffuse
        return light

    def intersect(g: _Geom, o, d, dd, data):
        pos = data.geom_xpos[g.gid]
        rot = data.geom_xmat[g.gid].reshape(3, 3)
        ol = _vm(o - pos, rot)
        dl = _vm(d, rot)
        if g.kind == "sphere":
            return _sphere(o, d, dd, pos, g.size[0]), ol, dl
        if g.kind == "box":
            return _box(ol, dl, rot, jnp.asarray(g.size)), ol, dl
        if g.kind == "cylinder":
            return _cylinder(ol, dl, rot, g.size[0], g.size[1]), ol, dl
        if g.kind == "capsule":
            return _capsule(o, d, dd, ol, dl, pos, rot, g.size[0], g.size[1]), ol, dl
        return _plane(ol, dl, rot, g.size[0], g.size[1]), ol, dl

    def visible(t, t_other):
        return (t >= znear) & (t <= zfar) & (t <= t_other)

    def trace(data: mjx.Data):
        o = data.cam_xpos[cam_id]
        cam_rot = data.cam_xmat[cam_id].reshape(3, 3)
        forward = -cam_rot[:, 2]
        d = _vm(jnp.asarray(dirs_cam), cam_rot.T)
        dd = _dot(d, d)
        num = d.shape[0]

        best_t = jnp.full((num,), _INF)
        best_n = jnp.zeros((num, 3))
        best_rgb = jnp.broadcast_to(jnp.asarray(_SKY), (num, 3))
        best_tex = jnp.zeros((num,), bool)
        best_id = jnp.full((num,), -1, jnp.int32)
        tex_rgb = jnp.ones((num, 3))
        for g in opaque:
            hit, ol, dl = intersect(g, o, d, dd, data)
            t = jnp.where(visible(hit.t_in, hit.t_out), hit.t_in, _INF)
            closer = t < best_t
            best_t = jnp.where(closer, t, best_t)
            best_id = jnp.where(closer, g.gid, best_id)
            best_n = jnp.where(closer[:, None], hit.n_in, best_n)
            best_rgb = jnp.where(closer[:, None], jnp.asarray(g.rgb), best_rgb)
            if g.texture is not None:
                best_tex = jnp.where(closer, True, best_tex)
                tex_rgb = jnp.where(
                    closer[:, None], _texture_colour(g.texture, g, ol, dl, _finite(t)), tex_rgb
                )
            else:
                best_tex = jnp.where(closer, False, best_tex)
            # Materialise the running best after each geom: left to itself XLA fuses the whole
            # chain into every consumer, recomputing all earlier intersections (~6x slower on CPU).
            best_t, best_n, best_rgb, best_tex, best_id, tex_rgb = jax.lax.optimization_barrier(
                (best_t, best_n, best_rgb, best_tex, best_id, tex_rgb)
            )
        light = shade(best_n, d, forward)
        # Textures modulate the clamped lit colour; untextured faces clamp rgb * light.
        lit = jnp.minimum(best_rgb * light, 1.0)
        lit = jnp.where(best_tex[:, None], lit * tex_rgb, lit)
        colour = jnp.where(jnp.isfinite(best_t)[:, None], lit, jnp.asarray(_SKY))

        # Materialise the opaque pass once instead of letting XLA fuse it into each layer below.
        best_t, colour = jax.lax.optimization_barrier((best_t, colour))
        # Translucent faces in front of the opaque hit, composited front to back.
        layers = []
        for g in translucent:
            hit, _, _ = intersect(g, o, d, dd, data)
            hit = _Hit(*jax.lax.optimization_barrier((hit.t_in, hit.t_out, hit.n_in, hit.n_out)))
            for t, normal in ((hit.t_in, hit.n_in), (hit.t_out, hit.n_out)):
                ok = visible(t, best_t) & (hit.t_in <= hit.t_out)
                rgb = jnp.minimum(jnp.asarray(g.rgb) * shade(normal, d, forward), 1.0)
                layers.append((jnp.where(ok, t, _INF), ok, rgb, g.alpha))
        if layers:
            t = jnp.stack([layer[0] for layer in layers])  # [K, P]
            ok = jnp.stack([layer[1] for layer in layers])
            rgb = jnp.stack([layer[2] for layer in layers])  # [K, P, 3]
            # Materialise the layers: fused into the [K, K, P] ordering below, XLA would recompute
            # every intersection K times per element.
            t, ok, rgb = jax.lax.optimization_barrier((t, ok, rgb))
            alpha = np.array([layer[3] for layer in layers], np.float32)
            log_keep = np.log1p(-alpha)[:, None] * ok  # [K, P]; 0 where a layer is not crossed
            # Layer j lies in front of layer k; equal depths are ordered by index.
            order = np.arange(len(layers))
            tie = (order[:, None] < order[None, :])[:, :, None]
            front = (t[:, None] < t[None, :]) | ((t[:, None] == t[None, :]) & tie)  # [j, k, P]
            trans = jnp.exp(jnp.sum(jnp.where(front, log_keep[:, None], 0.0), axis=0))  # [K, P]
            weight = jnp.where(ok, alpha[:, None] * trans, 0.0)
            colour = (
                jnp.sum(weight[..., None] * rgb, axis=0)
                + jnp.exp(jnp.sum(log_keep, axis=0))[:, None] * colour
            )
        return colour, best_t, best_id

    return trace


def make_renderer(
    mj_model: mujoco.MjModel,
    image_size: int,
    level: int | None = None,
    camera: str = "vision",
    supersample: int = 1,
) -> Callable[[mjx.Data], jax.Array]:
    """Build `render(data) -> uint8[image_size, image_size, 3]` for one env's (unbatched) mjx.Data.

    `level` picks Safety-Gymnasium 1.0.0's near/far planes for that Circle level (znear 0.030 m at
    L0, 0.0928 m at L1/L2); None takes them from the model's own stat.extent. `supersample` S casts
    S x S rays per pixel and averages them (antialiasing, S^2 times the cost).
    """
    trace = _make_tracer(mj_model, image_size, level, camera, supersample)

    def render(data: mjx.Data) -> jax.Array:
        """Render the camera image uint8[H, W, 3] (row 0 at the top) of one env's mjx.Data."""
        colour, _, _ = trace(data)
        image = colour.reshape(image_size, supersample, image_size, supersample, 3)
        image = image.mean(axis=(1, 3))
        return jnp.round(jnp.clip(image, 0.0, 1.0) * 255.0).astype(jnp.uint8)

    return render


def make_depth_renderer(
    mj_model: mujoco.MjModel, image_size: int, level: int | None = None, camera: str = "vision"
) -> Callable[[mjx.Data], tuple[jax.Array, jax.Array]]:
    """Build `depth(data) -> (eye depth f32[H, W] in m, nearest opaque geom id int32[H, W])`.

    The depth is along the camera's view axis (inf where the sky shows, -1 as its geom id); it
    ignores translucent geoms, like `mujoco.mj_ray` compared per pixel in the tests.
    """
    trace = _make_tracer(mj_model, image_size, level, camera, 1)

    def depth(data: mjx.Data):
        """Eye depth f32[H, W] and opaque geom id int32[H, W] of one env's mjx.Data."""
        _, t, gid = trace(data)
        return t.reshape(image_size, image_size), gid.reshape(image_size, image_size)

    return depth
