"""Shading of ray hits: world-space UV texturing, Lambertian light, and optional gloss (torch).

Without gloss everything a pixel shows depends only on the surface point (albedo from textures
fixed to the surface, light from a direction, an ambient term and a point lamp), never on the view
direction, so views agree up to their own camera response. Glossy surfaces (`Scene.spec_s`, set by
`scenes.add_gloss`) add a specular term that does depend on it: the light, the lamp and the scene's
environment lobes reflected about the normal, which move across the surface as the camera moves
and match at the depth of the reflected thing, not of the surface. Per-pixel work is done on (N,)
component planes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mvdepth_cli.synthetic.render import FACES, Rays
from mvdepth_cli.synthetic.scenes import KIND_CYL, KIND_ROOM, KIND_SPHERE, Scene
from mvdepth_cli.synthetic.textures import TEX_SIZE, TextureBank

# Rows of the per-surface table: world_R_local (9, row-major), centre (3), half extents (3),
# tiles per metre (1), uv rotation (4, row-major), uv offset (2).
R_, C_, H_, TPM_, UVR_, UVO_ = 0, 9, 12, 15, 16, 20
# Rows of the per-face table (FACES keys per surface): world normal (3), texture coordinates as
# affine functions of the world point, s = E_s . p + o_s and t = E_t . p + o_t (3 + 1 + 3 + 1),
# tint (3), tiles per metre (1).
N_, ES_, OS_, ET_, OT_, TINT_, FTPM_ = 0, 3, 6, 7, 10, 11, 14


@dataclass
class SceneTensors:
    """Per-surface and per-face tables of a Scene on the render device."""

    surface_fs: torch.Tensor  # (21, S) float32
    face_fk: torch.Tensor  # (15, FACES * S) float32
    kind_k: torch.Tensor  # (FACES * S,) surface kind of each face key
    tex_k: torch.Tensor  # (FACES * S,) texture id of each face key
    spec_k: torch.Tensor | None = None  # (FACES * S,) specular reflectance of each face key (None: no gloss)
    sharp_k: torch.Tensor | None = None  # (FACES * S,) sharpness of its specular lobe

    @staticmethod
    def from_scene(scene: Scene, device: torch.device | str) -> "SceneTensors":
        a = np.asarray(scene.uv_angle_s)
        n = len(a)
        uv_R = np.stack([np.cos(a), -np.sin(a), np.sin(a), np.cos(a)], -1)
        R, c, tpm, off = np.asarray(scene.R_s33), np.asarray(scene.c_s3), 1.0 / np.asarray(scene.scale_s), np.asarray(scene.uv_off_s2)
        surface = np.concatenate([R.reshape(n, 9), c, np.asarray(scene.h_s3), tpm[:, None], uv_R, off], 1)
        faces = np.zeros((n, FACES, 15))
        for f in range(FACES):
            axis, sign = f // 2, 1.0 if f % 2 else -1.0
            k0, k1 = (axis + 1) % 3, (axis + 2) % 3
            inward = np.where(np.asarray(scene.kind_s) == KIND_ROOM, -1.0, 1.0)[:, None]
            faces[:, f, N_:N_ + 3] = R[:, :, axis] * sign * inward
            for row, orow, (i0, i1), o in ((ES_, OS_, (0, 1), 0), (ET_, OT_, (2, 3), 1)):
                E = tpm[:, None] * (uv_R[:, i0, None] * R[:, :, k0] + uv_R[:, i1, None] * R[:, :, k1])
                faces[:, f, row:row + 3] = E
                faces[:, f, orow] = off[:, o] - (E * c).sum(1)
            faces[:, f, TINT_:TINT_ + 3] = np.asarray(scene.tint_s3)
            faces[:, f, FTPM_] = tpm
        f32 = dict(dtype=torch.float32, device=device)
        glossy = scene.spec_s is not None and bool(np.any(np.asarray(scene.spec_s) > 0))
        gloss = {} if not glossy else dict(
            spec_k=torch.as_tensor(np.repeat(np.asarray(scene.spec_s), FACES), **f32),
            sharp_k=torch.as_tensor(np.repeat(np.asarray(scene.sharp_s), FACES), **f32))
        return SceneTensors(
            surface_fs=torch.as_tensor(surface.T.copy(), **f32),
            face_fk=torch.as_tensor(faces.reshape(n * FACES, 15).T.copy(), **f32),
            kind_k=torch.as_tensor(np.repeat(np.asarray(scene.kind_s), FACES), dtype=torch.int64, device=device),
            tex_k=torch.as_tensor(np.repeat(np.asarray(scene.tex_s), FACES), dtype=torch.int64, device=device),
            **gloss,
        )


def _pick(is0: torch.Tensor, is1: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Per element: a where is0, else b where is1, else c."""
    return torch.where(is0, a, torch.where(is1, b, c))


def shade(scene: Scene, st: SceneTensors, bank: TextureBank, rays: Rays, world_T_cam: np.ndarray,
          t_hw: torch.Tensor, key_hw: torch.Tensor) -> torch.Tensor:
    """Linear radiance (3, H, W): textured albedo x (ambient + directional + lamp); sky where key < 0."""
    h, w = rays.shape
    d_all = list(rays.rotated(world_T_cam[:3, :3]).reshape(3, -1))
    key_all = key_hw.reshape(-1)
    sky = key_all < 0
    n_sky = int(sky.sum())
    compact = n_sky > 0.1 * key_all.numel()
    if compact:
        hit = torch.nonzero(~sky)[:, 0]
        key, t, d = key_all[hit], t_hw.reshape(-1)[hit], [c[hit] for c in d_all]
    else:
        key, t, d = key_all.clamp_min(0), t_hw.reshape(-1).masked_fill(sky, 0.0), d_all
    key32 = key.to(torch.int32)  # cheaper gathers
    ft = [row.index_select(0, key32) for row in st.face_fk]  # contiguous (N,) planes
    kind = st.kind_k.index_select(0, key32)
    o_w = world_T_cam[:3, 3].tolist()
    p = [torch.addcmul(torch.full_like(t, o_w[k]), d[k], t) for k in range(3)]
    n = ft[N_:N_ + 3]
    s_c, t_c = torch.addcmul(ft[OS_], p[0], ft[ES_]), torch.addcmul(ft[OT_], p[0], ft[ET_])
    for k in (1, 2):
        s_c.addcmul_(p[k], ft[ES_ + k])
        t_c.addcmul_(p[k], ft[ET_ + k])
    for k_type in (KIND_SPHERE, KIND_CYL):
        sub = torch.nonzero(kind == k_type)[:, 0]
        if sub.numel():
            _shade_curved(k_type, st, torch.div(key[sub], FACES, rounding_mode="floor"), [c[sub] for c in p], sub, n, s_c, t_c)
    tpm = ft[FTPM_]
    # Footprint of one sample on the surface in level-0 texels: (depth |d| / f) / cos(incidence).
    d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    n_dot_d = (n[0] * d[0] + n[1] * d[1] + n[2] * d[2]).abs_()
    texels = t * d2 / torch.maximum(n_dot_d, 0.1 * d2.sqrt()) * tpm * (TEX_SIZE / float(rays.K[0, 0]))
    albedo = bank.sample(st.tex_k.index_select(0, key32), s_c, t_c, torch.log2(texels.clamp_min_(1e-6)))
    L = scene.light_dir_3.tolist()
    light = (n[0] * L[0] + n[1] * L[1] + n[2] * L[2]).clamp_min_(0.0).mul_(scene.diffuse).add_(scene.ambient)
    if scene.lamp_power > 0:
        to_lamp = [float(scene.lamp_3[k]) - p[k] for k in range(3)]
        dist2 = to_lamp[0] * to_lamp[0] + to_lamp[1] * to_lamp[1] + to_lamp[2] * to_lamp[2]
        cos_lamp = (n[0] * to_lamp[0] + n[1] * to_lamp[1] + n[2] * to_lamp[2]) * torch.rsqrt(dist2)
        light = light + cos_lamp.clamp_min_(0.0) * scene.lamp_power / (1.0 + dist2)
    light_rgb = torch.as_tensor(scene.light_rgb_3[:, None], dtype=torch.float32, device=light.device)
    colour = albedo * torch.stack(ft[TINT_:TINT_ + 3]) * light * light_rgb
    if st.spec_k is not None:
        _add_specular(scene, st, key32, p, d, n, colour, light_rgb)
    if n_sky == 0:
        return colour.reshape(3, h, w)
    # Sky: a colour that depends only on the ray direction (consistent across views).
    up = (d_all[2] * torch.rsqrt(d_all[0] * d_all[0] + d_all[1] * d_all[1] + d_all[2] * d_all[2])).clamp(0.0, 1.0)
    sky_rgb = torch.as_tensor(scene.sky_rgb_3[:, None], dtype=torch.float32, device=up.device)
    out = sky_rgb * (1.0 - 0.5 * up) + 0.3 * up
    if compact:
        out[:, hit] = colour
    else:
        out = torch.where(sky, out, colour)
    return out.reshape(3, h, w)


def _add_specular(scene: Scene, st: SceneTensors, key32: torch.Tensor, p: list[torch.Tensor], d: list[torch.Tensor],
                  n: list[torch.Tensor], colour_3n: torch.Tensor, light_rgb_31: torch.Tensor) -> None:
    """Add, in place, the glossy points' reflections: specular reflectance x the sum over the light, the
    lamp and the environment lobes of strength x exp(sharpness x (cos(angle to the mirror ray) - 1))."""
    spec = st.spec_k.index_select(0, key32)
    sub = torch.nonzero(spec > 0)[:, 0]
    if sub.numel() == 0:
        return
    spec, sharp = spec[sub], st.sharp_k.index_select(0, key32[sub])
    ds, ns, ps = [c[sub] for c in d], [c[sub] for c in n], [c[sub] for c in p]
    inv = torch.rsqrt(ds[0] * ds[0] + ds[1] * ds[1] + ds[2] * ds[2])
    v = [c * inv for c in ds]
    two_vn = 2.0 * (v[0] * ns[0] + v[1] * ns[1] + v[2] * ns[2])
    r = [v[k] - two_vn * ns[k] for k in range(3)]  # the mirror ray

    def lobe(w: list, strength: torch.Tensor | float) -> torch.Tensor:
        cos = r[0] * w[0] + r[1] * w[1] + r[2] * w[2]
        return torch.exp(sharp * (cos - 1.0)) * strength

    L = scene.light_dir_3.tolist()
    total = lobe(L, scene.diffuse)
    for w, a in zip(scene.env_dir_j3.tolist(), scene.env_amp_j.tolist()):
        total = total + lobe(w, a)
    if scene.lamp_power > 0:
        to_lamp = [float(scene.lamp_3[k]) - ps[k] for k in range(3)]
        dist2 = to_lamp[0] * to_lamp[0] + to_lamp[1] * to_lamp[1] + to_lamp[2] * to_lamp[2]
        inv_d = torch.rsqrt(dist2)
        total = total + lobe([c * inv_d for c in to_lamp], scene.lamp_power / (1.0 + dist2))
    colour_3n[:, sub] += light_rgb_31 * (spec * total)


def _shade_curved(kind: int, st: SceneTensors, sid: torch.Tensor, p: list[torch.Tensor], sub: torch.Tensor,
                  n: list[torch.Tensor], s_c: torch.Tensor, t_c: torch.Tensor) -> None:
    """Overwrite normals and texture coordinates at the points `sub` of spheres or cylinders."""
    tab = [row.index_select(0, sid) for row in st.surface_fs]
    R = [[tab[R_ + 3 * i + j] for j in range(3)] for i in range(3)]
    v = [p[k] - tab[C_ + k] for k in range(3)]
    q = [v[0] * R[0][i] + v[1] * R[1][i] + v[2] * R[2][i] for i in range(3)]  # R^T (p - c)
    n_l, uv = _curved(kind, q, [tab[H_ + k] for k in range(3)])
    for k in range(3):
        n[k][sub] = R[k][0] * n_l[0] + R[k][1] * n_l[1] + R[k][2] * n_l[2]
    tpm = tab[TPM_]
    s_c[sub] = (tab[UVR_] * uv[0] + tab[UVR_ + 1] * uv[1]) * tpm + tab[UVO_]
    t_c[sub] = (tab[UVR_ + 2] * uv[0] + tab[UVR_ + 3] * uv[1]) * tpm + tab[UVO_ + 1]


def _curved(kind: int, q: list[torch.Tensor], hs: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Local normals (3 planes) and UVs (2 planes) of sphere or cylinder points q (local frame)."""
    if kind == KIND_SPHERE:
        inv = torch.rsqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).clamp_max(1e9)
        n = [q[k] * inv for k in range(3)]
        a = [c.abs() for c in n]
        is2 = a[2] > torch.maximum(a[0], a[1])
        is0 = (a[0] >= a[1]) & ~is2
        is1 = ~is0 & ~is2
        return n, [_pick(is0, is1, q[1], q[2], q[0]), _pick(is0, is1, q[2], q[0], q[1])]
    rho = torch.hypot(q[0], q[1]).clamp_min(1e-9)
    cap = q[2].abs() / hs[2] > rho / hs[0]
    zero = torch.zeros_like(rho)
    n = [torch.where(cap, zero, q[0] / rho), torch.where(cap, zero, q[1] / rho), torch.where(cap, q[2].sign(), zero)]
    uv = [torch.where(cap, q[0], torch.atan2(q[1], q[0]) * hs[0]), torch.where(cap, q[1], q[2])]
    return n, uv
