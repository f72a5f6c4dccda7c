//! The reference renderer: the original ray caster, one ray per sample.
//!
//! The scene is simple enough to intersect analytically (one wall plane, the
//! floor, at most one box), so each sample costs one ray: intersect, pick the
//! decal or wall texture under the hit point, sample it from a mip level that
//! matches the footprint, light it. It is kept as the ground truth the
//! rasterizer ([`super::raster`]) is tested and benchmarked against, for
//! supersampled renders (`supersampling` > 1), and for the poses the
//! rasterizer does not handle (a camera behind the wall, under the floor or
//! inside the occluder).

use nalgebra::{Isometry3, Point3, Vector3};

use super::{frac, quantize, RenderConfig, MAX_DECALS};
use crate::ibvs::camera::PinholeCamera;
use crate::plant::texture::{fast_log2, Texture};
use crate::plant::world::{ray_box, World};

/// A decal with everything the inner loop needs precomputed.
#[derive(Clone, Copy)]
struct PreparedDecal<'a> {
    x0: f64,
    x1: f64,
    z0: f64,
    z1: f64,
    inv_w: f64,
    inv_h: f64,
    /// log2(texels per metre) of level 0.
    lod_bias: f32,
    texture: &'a Texture,
}

/// Per-frame constants.
pub(super) struct Frame<'a> {
    origin: Point3<f64>,
    light: Point3<f64>,
    /// Specular spot on the wall: (x, z, 1 / (2 sigma^2), intensity).
    spot: Option<(f64, f64, f64, f32)>,
    occluder: Option<(Point3<f64>, Point3<f64>, [f32; 3])>,
    decals: [Option<PreparedDecal<'a>>; MAX_DECALS],
    decal_count: usize,
    wall_lod_bias: f32,
    floor_lod_bias: f32,
    world: &'a World,
    config: &'a RenderConfig,
    /// 1 / focal length (mean of fx, fy) divided by the supersampling.
    inv_focal: f64,
}

pub(super) fn log2_density(texels: u32, metres: f64) -> f32 {
    if metres > 0.0 && texels > 0 {
        (texels as f64 / metres).log2() as f32
    } else {
        0.0
    }
}

impl<'a> Frame<'a> {
    pub(super) fn new(world: &'a World, config: &'a RenderConfig, w_t_c: &Isometry3<f64>, time: f64) -> Self {
        let origin = Point3::from(w_t_c.translation.vector);
        let light = world.lighting.light_at(time);
        // The specular spot: where the line from the camera to the light's
        // mirror image (through the wall plane) meets the wall.
        let spot = world.lighting.specular.and_then(|s| {
            let mirror = Point3::new(light.x, -light.y, light.z);
            let d = mirror - origin;
            if origin.y < 0.0 && d.y > 1e-9 && s.sigma > 0.0 {
                let t = -origin.y / d.y;
                let p = origin + d * t;
                Some((p.x, p.z, 1.0 / (2.0 * s.sigma * s.sigma), s.intensity))
            } else {
                None
            }
        });
        let occluder = world.occluder.map(|o| {
            let (lo, hi) = o.bounds_at(time);
            (lo, hi, o.color)
        });
        let decals = std::array::from_fn(|i| {
            world.decals.get(i).map(|d| PreparedDecal {
                x0: d.center[0] - d.size[0] / 2.0,
                x1: d.center[0] + d.size[0] / 2.0,
                z0: d.center[1] - d.size[1] / 2.0,
                z1: d.center[1] + d.size[1] / 2.0,
                inv_w: 1.0 / d.size[0].max(1e-9),
                inv_h: 1.0 / d.size[1].max(1e-9),
                lod_bias: log2_density(d.texture.width(), d.size[0]),
                texture: &d.texture,
            })
        });
        let cam = &config.camera;
        let ss = config.supersampling.max(1) as f64;
        Self {
            origin,
            light,
            spot,
            occluder,
            decals,
            decal_count: world.decals.len().min(MAX_DECALS),
            wall_lod_bias: log2_density(world.wall.texture.width(), world.wall.tile_metres),
            floor_lod_bias: log2_density(world.floor.texture.width(), world.floor.tile_metres),
            world,
            config,
            inv_focal: 2.0 / (cam.fx + cam.fy) / ss,
        }
    }

    /// Diffuse + ambient light factor at `p` with surface normal `n`
    /// (computed in f32: it only scales a colour).
    #[inline(always)]
    fn light_factor(&self, p: &Point3<f64>, n: &Vector3<f64>) -> f32 {
        let lx = (self.light.x - p.x) as f32;
        let ly = (self.light.y - p.y) as f32;
        let lz = (self.light.z - p.z) as f32;
        let d2 = lx * lx + ly * ly + lz * lz;
        let ndotl = (n.x as f32 * lx + n.y as f32 * ly + n.z as f32 * lz).max(0.0);
        let lt = &self.world.lighting;
        lt.ambient + lt.diffuse * ndotl / (d2.sqrt().max(1e-6) * (1.0 + lt.attenuation * d2))
    }

    /// log2 of the pixel footprint (m) at ray parameter `t` on a surface
    /// whose normal has |cos| = `cos_n` * |d| with the ray.
    #[inline(always)]
    fn lod_base(&self, t: f64, d_norm2: f64, d_n: f64) -> f32 {
        if !self.config.mipmaps {
            return f32::NEG_INFINITY;
        }
        let footprint = (t * d_norm2 * self.inv_focal) as f32 / (d_n.abs() as f32).max(1e-9);
        fast_log2(footprint)
    }

    /// The colour seen along world direction `d` (not normalized; its
    /// camera-frame z is 1, so `t` is the depth).
    #[inline(always)]
    pub(super) fn trace(&self, d: &Vector3<f64>) -> [f32; 3] {
        let o = &self.origin;
        let world = self.world;
        let filter = self.config.filter;
        let mut best = f64::INFINITY;
        #[derive(Clone, Copy)]
        enum Hit {
            None,
            Wall,
            Floor,
            Box(usize, f64),
        }
        let mut hit = Hit::None;
        let wall = &world.wall;
        if o.y < 0.0 && d.y > 1e-12 {
            let t = -o.y / d.y;
            let x = o.x + t * d.x;
            let z = o.z + t * d.z;
            if z >= 0.0 && z <= wall.height && x.abs() <= wall.half_width {
                best = t;
                hit = Hit::Wall;
            }
        }
        if o.z > 0.0 && d.z < -1e-12 {
            let t = -o.z / d.z;
            if t < best && o.y + t * d.y <= 0.0 {
                best = t;
                hit = Hit::Floor;
            }
        }
        if let Some((lo, hi, _)) = &self.occluder {
            if let Some((t, n)) = ray_box(o, d, lo, hi) {
                if t < best {
                    best = t;
                    let axis = if n.x != 0.0 {
                        0
                    } else if n.y != 0.0 {
                        1
                    } else {
                        2
                    };
                    hit = Hit::Box(axis, n[axis]);
                }
            }
        }
        match hit {
            Hit::Wall => {
                let t = best;
                let p = o + d * t;
                let lod = self.lod_base(t, d.norm_squared(), d.y);
                let mut albedo = None;
                for dec in self.decals[..self.decal_count].iter().flatten() {
                    if p.x >= dec.x0 && p.x <= dec.x1 && p.z >= dec.z0 && p.z <= dec.z1 {
                        let u = ((p.x - dec.x0) * dec.inv_w) as f32;
                        let v = ((dec.z1 - p.z) * dec.inv_h) as f32;
                        albedo = Some(dec.texture.sample(u, v, lod + dec.lod_bias, filter));
                        break;
                    }
                }
                let rgb = match albedo {
                    Some(a) => a,
                    None => {
                        let inv_tile = 1.0 / wall.tile_metres;
                        let u = ((p.x + wall.tile_offset[0]) * inv_tile) as f32;
                        let v = ((wall.height - p.z + wall.tile_offset[1]) * inv_tile) as f32;
                        let a = wall.texture.sample(frac(u), frac(v), lod + self.wall_lod_bias, filter);
                        [a[0] * wall.tint[0], a[1] * wall.tint[1], a[2] * wall.tint[2]]
                    }
                };
                let k = self.light_factor(&p, &Vector3::new(0.0, -1.0, 0.0));
                let mut out = [rgb[0] * k, rgb[1] * k, rgb[2] * k];
                if let Some((sx, sz, inv2s2, intensity)) = self.spot {
                    let r2 = (p.x - sx).powi(2) + (p.z - sz).powi(2);
                    let e = r2 * inv2s2;
                    if e < 12.0 {
                        let add = intensity * (-e as f32).exp();
                        for c in &mut out {
                            *c += add;
                        }
                    }
                }
                out
            }
            Hit::Floor => {
                let t = best;
                let p = o + d * t;
                let lod = self.lod_base(t, d.norm_squared(), d.z);
                let f = &world.floor;
                let inv_tile = 1.0 / f.tile_metres;
                let u = (p.x * inv_tile) as f32;
                let v = (p.y * inv_tile) as f32;
                let a = f.texture.sample(frac(u), frac(v), lod + self.floor_lod_bias, filter);
                let k = self.light_factor(&p, &Vector3::new(0.0, 0.0, 1.0));
                [a[0] * f.tint[0] * k, a[1] * f.tint[1] * k, a[2] * f.tint[2] * k]
            }
            Hit::Box(axis, sign) => {
                let p = o + d * best;
                let mut n = Vector3::zeros();
                n[axis] = sign;
                let color = self.occluder.map(|(_, _, c)| c).unwrap_or([60.0; 3]);
                let k = self.light_factor(&p, &n);
                [color[0] * k, color[1] * k, color[2] * k]
            }
            Hit::None => {
                let up = (d.z / d.norm().max(1e-12)).clamp(0.0, 1.0) as f32;
                let [h, z] = world.backdrop;
                [
                    h[0] + (z[0] - h[0]) * up,
                    h[1] + (z[1] - h[1]) * up,
                    h[2] + (z[2] - h[2]) * up,
                ]
            }
        }
    }
}

/// Shades rows `first_row..` of the image into `lines` (whole rows of RGB8),
/// one ray per pixel centre.
pub(super) fn shade_rows(frame: &Frame<'_>, w_t_c: &Isometry3<f64>, first_row: usize, lines: &mut [u8]) {
    let cam = &frame.config.camera;
    let (c0, c1, c2) = camera_axes(w_t_c);
    let (inv_fx, inv_fy) = (1.0 / cam.fx, 1.0 / cam.fy);
    let width = cam.width as usize;
    for (i, line) in lines.chunks_exact_mut(width * 3).enumerate() {
        let yn = ((first_row + i) as f64 - cam.cy) * inv_fy;
        let base = c2 + c1 * yn;
        let x_first = -cam.cx * inv_fx;
        for (col, px) in line.chunks_exact_mut(3).enumerate() {
            let xn = x_first + col as f64 * inv_fx;
            let d = base + c0 * xn;
            let rgb = frame.trace(&d);
            px[0] = quantize(rgb[0]);
            px[1] = quantize(rgb[1]);
            px[2] = quantize(rgb[2]);
        }
    }
}

/// Shades the whole image with `n` x `n` rays per pixel on a regular grid,
/// averaging the clamped colours (box filter).
pub(super) fn shade_supersampled(frame: &Frame<'_>, w_t_c: &Isometry3<f64>, n: u32, data: &mut [u8]) {
    let cam: &PinholeCamera = &frame.config.camera;
    let (c0, c1, c2) = camera_axes(w_t_c);
    let (inv_fx, inv_fy) = (1.0 / cam.fx, 1.0 / cam.fy);
    let width = cam.width as usize;
    let nf = n as f64;
    let inv_n2 = 1.0 / (nf * nf) as f32;
    for (row, line) in data.chunks_exact_mut(width * 3).enumerate() {
        for (col, px) in line.chunks_exact_mut(3).enumerate() {
            let mut acc = [0.0f32; 3];
            for sy in 0..n {
                let yn = (row as f64 + (sy as f64 + 0.5) / nf - 0.5 - cam.cy) * inv_fy;
                for sx in 0..n {
                    let xn = (col as f64 + (sx as f64 + 0.5) / nf - 0.5 - cam.cx) * inv_fx;
                    let d = c2 + c1 * yn + c0 * xn;
                    let rgb = frame.trace(&d);
                    for k in 0..3 {
                        acc[k] += rgb[k].clamp(0.0, 255.0);
                    }
                }
            }
            for k in 0..3 {
                px[k] = quantize(acc[k] * inv_n2);
            }
        }
    }
}

/// The camera's x, y, z axes in the world frame.
fn camera_axes(w_t_c: &Isometry3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let rot = w_t_c.rotation.to_rotation_matrix();
    let r = rot.matrix();
    (
        r.column(0).into_owned(),
        r.column(1).into_owned(),
        r.column(2).into_owned(),
    )
}
