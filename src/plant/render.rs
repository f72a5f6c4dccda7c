//! A pure-Rust ray-casting camera for the simulated worlds.
//!
//! The scene is simple enough to intersect analytically (one wall plane, the
//! floor, at most one box), so each pixel costs one ray: intersect, pick the
//! decal or wall texture under the hit point, sample it from a mip level that
//! matches the pixel's footprint, light it, and quantize. There are no
//! per-frame allocations once `out` has the right size, and the result
//! depends only on (world, camera, pose, time).

use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::texture::{fast_floor, fast_log2, Filter, Texture};
use super::world::{ray_box, ImageEffects, World};
use super::PlantError;
use crate::ibvs::camera::PinholeCamera;
use crate::image::RgbImage;

/// Renderer settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RenderConfig {
    /// The camera (image size and intrinsics).
    pub camera: PinholeCamera,
    /// Texel filter within a mip level.
    pub filter: Filter,
    /// Rays per pixel along each axis (1 = off). Anti-aliases the decal
    /// edges at n^2 times the cost.
    pub supersampling: u32,
    /// Pick the mip level from the pixel footprint (off: always level 0,
    /// which aliases at a distance).
    pub mipmaps: bool,
    /// Apply the world's camera-side effects (exposure, contrast).
    pub apply_effects: bool,
}

impl Default for RenderConfig {
    /// The paper's 640x480 camera, bilinear filtering with mip-mapping, no
    /// supersampling, the world's image effects applied.
    fn default() -> Self {
        Self {
            camera: PinholeCamera::paper(),
            filter: Filter::Bilinear,
            supersampling: 1,
            mipmaps: true,
            apply_effects: true,
        }
    }
}

/// Renders frames with a fixed configuration.
#[derive(Debug, Clone, Copy, Default)]
pub struct Renderer {
    pub config: RenderConfig,
}

/// Largest number of wall decals taken into account per frame.
pub const MAX_DECALS: usize = 32;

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
struct Frame<'a> {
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

fn log2_density(texels: u32, metres: f64) -> f32 {
    if metres > 0.0 && texels > 0 {
        (texels as f64 / metres).log2() as f32
    } else {
        0.0
    }
}

impl<'a> Frame<'a> {
    fn new(world: &'a World, config: &'a RenderConfig, w_t_c: &Isometry3<f64>, time: f64) -> Self {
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
    fn trace(&self, d: &Vector3<f64>) -> [f32; 3] {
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

/// x - floor(x), in [0, 1), without a libm call; keeps tiled texture
/// coordinates small so f32 keeps its precision far from the origin.
#[inline]
fn frac(x: f32) -> f32 {
    x - fast_floor(x) as f32
}

#[inline]
fn quantize(v: f32) -> u8 {
    // NaN casts to 0 in Rust; clamp keeps the rest in range.
    (v + 0.5).clamp(0.0, 255.0) as u8
}

/// Resizes `out` to `width x height` RGB8 when it is not already.
fn fit_image(out: &mut RgbImage, width: u32, height: u32) {
    let len = width as usize * height as usize * 3;
    if out.width != width || out.height != height || out.data.len() != len {
        out.width = width;
        out.height = height;
        out.data.resize(len, 0);
    }
}

impl Renderer {
    pub fn new(config: RenderConfig) -> Self {
        Self { config }
    }

    /// Renders the world as seen by a camera at wT_c = `w_t_c` (optical
    /// frame) at world time `time` into `out`, resizing it to the camera's
    /// size if needed.
    pub fn render(
        &self,
        world: &World,
        w_t_c: &Isometry3<f64>,
        time: f64,
        out: &mut RgbImage,
    ) -> Result<(), PlantError> {
        let cfg = &self.config;
        let cam = &cfg.camera;
        cam.validate().map_err(|e| PlantError::InvalidCamera(e.to_string()))?;
        if cam.width == 0 || cam.height == 0 || cam.width > 16384 || cam.height > 16384 {
            return Err(PlantError::ImageSize(format!(
                "camera size {}x{} is not renderable",
                cam.width, cam.height
            )));
        }
        let pose_ok = w_t_c
            .translation
            .vector
            .iter()
            .chain(w_t_c.rotation.coords.iter())
            .all(|v| v.is_finite());
        if !pose_ok {
            return Err(PlantError::NonFinite("camera pose"));
        }
        if !time.is_finite() {
            return Err(PlantError::NonFinite("render time"));
        }
        if !(1..=8).contains(&cfg.supersampling) {
            return Err(PlantError::InvalidParameter(format!(
                "supersampling {} not in 1..=8",
                cfg.supersampling
            )));
        }
        fit_image(out, cam.width, cam.height);

        let frame = Frame::new(world, cfg, w_t_c, time);
        let rot = w_t_c.rotation.to_rotation_matrix();
        let r = rot.matrix();
        let c0 = r.column(0).into_owned();
        let c1 = r.column(1).into_owned();
        let c2 = r.column(2).into_owned();
        let (inv_fx, inv_fy) = (1.0 / cam.fx, 1.0 / cam.fy);
        let ss = cfg.supersampling.max(1);
        let width = cam.width as usize;
        if ss == 1 {
            // Rows are independent: split them over the cores (the frame
            // period is 33 ms and a single core needs about 18 ms here).
            let threads = render_threads(cam.height as usize);
            let rows_per_chunk = (cam.height as usize).div_ceil(threads);
            let frame = &frame;
            let shade_rows = |first_row: usize, lines: &mut [u8]| {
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
            };
            if threads <= 1 {
                shade_rows(0, &mut out.data);
            } else {
                std::thread::scope(|scope| {
                    for (k, chunk) in out.data.chunks_mut(rows_per_chunk * width * 3).enumerate() {
                        let shade_rows = &shade_rows;
                        scope.spawn(move || shade_rows(k * rows_per_chunk, chunk));
                    }
                });
            }
        } else {
            let n = ss as f64;
            let inv_n2 = 1.0 / (n * n) as f32;
            for (row, line) in out.data.chunks_exact_mut(width * 3).enumerate() {
                for (col, px) in line.chunks_exact_mut(3).enumerate() {
                    let mut acc = [0.0f32; 3];
                    for sy in 0..ss {
                        let yn = (row as f64 + (sy as f64 + 0.5) / n - 0.5 - cam.cy) * inv_fy;
                        for sx in 0..ss {
                            let xn = (col as f64 + (sx as f64 + 0.5) / n - 0.5 - cam.cx) * inv_fx;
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
        if cfg.apply_effects {
            apply_image_effects(&world.effects, time, out);
        }
        Ok(())
    }
}

/// How many threads to shade with: the cores available (overridable with
/// `DEEP_IBVS_RENDER_THREADS`, e.g. 1 when sweeps already use every core),
/// at most one per 32 rows.
fn render_threads(rows: usize) -> usize {
    let available = std::thread::available_parallelism().map_or(1, |n| n.get());
    let wanted = std::env::var("DEEP_IBVS_RENDER_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or(available);
    wanted.clamp(1, (rows / 32).max(1))
}

/// Renders one frame with the default configuration for `camera`.
pub fn render(
    world: &World,
    camera: &PinholeCamera,
    w_t_c: &Isometry3<f64>,
    time: f64,
    out: &mut RgbImage,
) -> Result<(), PlantError> {
    Renderer::new(RenderConfig {
        camera: *camera,
        ..RenderConfig::default()
    })
    .render(world, w_t_c, time, out)
}

/// The camera-side post-processing of a world (exposure, contrast,
/// brightness), applied in place through a 256-entry lookup table.
pub fn apply_image_effects(effects: &ImageEffects, time: f64, image: &mut RgbImage) {
    if effects.is_identity() {
        return;
    }
    let exposure = effects.exposure_at(time);
    let mut lut = [0u8; 256];
    for (i, v) in lut.iter_mut().enumerate() {
        let x = i as f32;
        let y =
            (effects.contrast_pivot + effects.contrast * (x - effects.contrast_pivot)) * exposure + effects.brightness;
        *v = quantize(y);
    }
    for b in image.data.iter_mut() {
        *b = lut[*b as usize];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ibvs::camera::CameraMount;
    use crate::plant::world::WorldKind;
    use nalgebra::{Point2, Translation3, UnitQuaternion};
    use std::f64::consts::PI;

    fn camera_at(x: f64, y: f64, z: f64, yaw: f64) -> Isometry3<f64> {
        let w_t_b = Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
        );
        w_t_b * CameraMount::default().body_from_camera()
    }

    fn goal() -> Isometry3<f64> {
        camera_at(0.0, -0.8, 1.0, PI / 2.0)
    }

    fn start() -> Isometry3<f64> {
        camera_at(-1.0, -2.5, 1.5, PI / 2.0)
    }

    fn px(img: &RgbImage, p: Point2<f64>) -> [u8; 3] {
        img.get(p.x.round() as u32, p.y.round() as u32).unwrap_or_default()
    }

    fn lum(c: [u8; 3]) -> u32 {
        c.iter().map(|&v| v as u32).sum()
    }

    #[test]
    fn projected_corners_land_on_rendered_corners() {
        let cam = PinholeCamera::paper();
        let world = World::new(WorldKind::Ideal);
        for (k, pose) in [goal(), start(), camera_at(0.3, -1.2, 1.2, PI / 2.0 + 0.3)]
            .iter()
            .enumerate()
        {
            let mut img = RgbImage::new(1, 1);
            render(&world, &cam, pose, 0.0, &mut img).unwrap_or_else(|e| panic!("{e}"));
            let corners: Vec<_> = world
                .target_corners_in_camera(pose)
                .iter()
                .filter_map(|p| cam.project(p))
                .collect();
            assert_eq!(corners.len(), 4);
            let cx = corners.iter().map(|p| p.x).sum::<f64>() / 4.0;
            let cy = corners.iter().map(|p| p.y).sum::<f64>() / 4.0;
            for c in &corners {
                let dir = Point2::new(cx - c.x, cy - c.y).coords.normalize();
                let inside = Point2::from(c.coords + dir * 2.5);
                let outside = Point2::from(c.coords - dir * 2.5);
                // Just inside: the dark border / navy corner block of the
                // print (at the goal it is 6 px wide; from afar mip blur
                // mixes in the label); just outside: the light wall.
                let (i, o) = (lum(px(&img, inside)), lum(px(&img, outside)));
                assert!(o > 480, "pose {k}: outside {outside:?} = {o}");
                assert!(o > i + 200, "pose {k}: inside {inside:?} = {i}, outside {o}");
                if k == 0 {
                    assert!(i < 300, "goal: inside {inside:?} = {i}");
                }
            }
        }
    }

    #[test]
    fn render_is_deterministic_and_sized() {
        let world = World::new(WorldKind::Occlusion);
        let cam = PinholeCamera::paper();
        let mut a = RgbImage::new(3, 7);
        let mut b = RgbImage::new(640, 480);
        render(&world, &cam, &start(), 3.3, &mut a).unwrap_or_else(|e| panic!("{e}"));
        render(&world, &cam, &start(), 3.3, &mut b).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((a.width, a.height), (640, 480));
        assert_eq!(a, b);
    }

    #[test]
    fn every_world_renders_and_differs_from_ideal() {
        let cam = PinholeCamera::paper();
        let mut ideal = RgbImage::new(640, 480);
        render(&World::new(WorldKind::Ideal), &cam, &goal(), 0.0, &mut ideal).unwrap_or_else(|e| panic!("{e}"));
        for kind in WorldKind::ALL.into_iter().filter(|k| *k != WorldKind::Ideal) {
            let mut img = RgbImage::new(640, 480);
            render(&World::new(kind), &cam, &goal(), 0.0, &mut img).unwrap_or_else(|e| panic!("{e}"));
            let changed = img
                .data
                .chunks_exact(3)
                .zip(ideal.data.chunks_exact(3))
                .filter(|(a, b)| a != b)
                .count();
            assert!(changed > 2000, "{kind}: only {changed} pixels differ from ideal");
        }
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let world = World::new(WorldKind::Ideal);
        let mut img = RgbImage::new(1, 1);
        let mut cam = PinholeCamera::paper();
        assert!(render(&world, &cam, &goal(), f64::NAN, &mut img).is_err());
        let mut bad = goal();
        bad.translation.vector.x = f64::NAN;
        assert!(render(&world, &cam, &bad, 0.0, &mut img).is_err());
        cam.fx = 0.0;
        assert!(render(&world, &cam, &goal(), 0.0, &mut img).is_err());
        // Odd poses (behind the wall, looking up or down) still render.
        let cam = PinholeCamera::paper();
        for pose in [
            camera_at(0.0, 0.5, 1.0, PI / 2.0),
            camera_at(0.0, -1.0, 1.0, -PI / 2.0),
            camera_at(0.0, -1.0, -0.5, 0.0),
        ] {
            assert!(render(&world, &cam, &pose, 0.0, &mut img).is_ok());
        }
    }

    #[test]
    fn supersampling_renders_close_to_single_sample() {
        let world = World::new(WorldKind::Ideal);
        let cfg = RenderConfig {
            camera: PinholeCamera::new(160, 120, 115.5, 115.5, 80.0, 60.0).unwrap_or_default(),
            supersampling: 2,
            ..RenderConfig::default()
        };
        let mut a = RgbImage::new(1, 1);
        let mut b = RgbImage::new(1, 1);
        Renderer::new(cfg)
            .render(&world, &goal(), 0.0, &mut a)
            .unwrap_or_else(|e| panic!("{e}"));
        Renderer::new(RenderConfig {
            supersampling: 1,
            ..cfg
        })
        .render(&world, &goal(), 0.0, &mut b)
        .unwrap_or_else(|e| panic!("{e}"));
        let mean_diff: f64 = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>()
            / a.data.len() as f64;
        assert!(mean_diff < 12.0, "mean diff {mean_diff}");
    }

    /// Writes one PNG per world from the start and the goal pose to
    /// /tmp/plant_renders/ for eyeballing (`cargo test --lib plant -- --ignored`).
    #[test]
    #[ignore]
    fn save_renders_for_inspection() {
        let dir = std::path::Path::new("/tmp/plant_renders");
        std::fs::create_dir_all(dir).unwrap_or_else(|e| panic!("{e}"));
        let cam = PinholeCamera::paper();
        let mut img = RgbImage::new(640, 480);
        for kind in WorldKind::ALL {
            let world = World::new(kind);
            for (name, pose) in [
                ("start", start()),
                ("goal", goal()),
                ("low", camera_at(0.6, -2.2, 0.5, PI / 2.0 - 0.3)),
            ] {
                render(&world, &cam, &pose, 4.0, &mut img).unwrap_or_else(|e| panic!("{e}"));
                img.save_png(&dir.join(format!("{kind}_{name}.png")))
                    .unwrap_or_else(|e| panic!("{e}"));
            }
        }
        crate::plant::texture::target_texture()
            .save_png(&dir.join("target_texture.png"))
            .unwrap_or_else(|e| panic!("{e}"));
    }
}
