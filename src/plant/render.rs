//! The camera renderer for the simulated worlds, in pure Rust.
//!
//! [`Renderer::render`] rasterizes (module `raster`): the wall, its decals,
//! the floor and the occluder are convex polygons on planes, painted back to
//! front span by span with a homography per plane, and their edges are
//! anti-aliased by the exact area of each edge pixel inside them. The
//! original ray caster (module `reference`: one ray per pixel centre, no
//! anti-aliasing) stays as [`Renderer::render_reference`]: the tests and the
//! benchmark compare against it, `supersampling` > 1 uses it with n x n rays
//! per pixel, and the rasterizer hands it the poses it does not handle (a
//! camera behind the wall, under the floor or inside the occluder). Both
//! shade the same model (textures from a mip level that matches the pixel's
//! footprint, bilinear, the world's light and hotspot), have no per-frame
//! allocations once `out` has the right size, and give a result that depends
//! only on (world, camera, pose, time).

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::texture::{fast_floor, Filter};
use super::world::{ImageEffects, World};
use super::PlantError;
use crate::ibvs::camera::PinholeCamera;
use crate::image::RgbImage;

mod raster;
mod reference;

/// Renderer settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RenderConfig {
    /// The camera (image size and intrinsics).
    pub camera: PinholeCamera,
    /// Texel filter within a mip level.
    pub filter: Filter,
    /// 1: the rasterizer, edges anti-aliased analytically. n > 1: the
    /// reference ray caster with n x n rays per pixel (n^2 times its cost;
    /// the ground truth the rasterizer's edges are tested against).
    pub supersampling: u32,
    /// Pick the mip level from the pixel footprint (off: always level 0,
    /// which aliases at a distance).
    pub mipmaps: bool,
    /// Apply the world's camera-side effects (exposure, contrast).
    pub apply_effects: bool,
}

impl Default for RenderConfig {
    /// The paper's 640x480 camera, bilinear filtering with mip-mapping, no
    /// supersampling (the rasterizer), the world's image effects applied.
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
    /// Threads to shade rows on; `None`: [`render_threads`]'s choice.
    threads: Option<usize>,
}

/// Largest number of wall decals taken into account per frame.
pub const MAX_DECALS: usize = 32;

/// x - floor(x), in [0, 1), without a libm call; keeps tiled texture
/// coordinates small so f32 keeps its precision far from the origin.
#[inline(always)]
fn frac(x: f32) -> f32 {
    x - fast_floor(x) as f32
}

#[inline(always)]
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
        Self { config, threads: None }
    }

    /// The same renderer shading on exactly `threads` threads (at least 1,
    /// at most one per 32 rows), whatever `DEEP_IBVS_RENDER_THREADS` says.
    pub fn with_threads(self, threads: usize) -> Self {
        Self {
            threads: Some(threads.max(1)),
            ..self
        }
    }

    /// Renders the world as seen by a camera at wT_c = `w_t_c` (optical
    /// frame) at world time `time` into `out`, resizing it to the camera's
    /// size if needed: rasterized, or by the reference ray caster when
    /// `supersampling` > 1, the pose needs it, or the environment says
    /// `DEEP_IBVS_RENDERER=reference` (for comparisons, e.g. the
    /// simulator's speed with the old renderer).
    pub fn render(
        &self,
        world: &World,
        w_t_c: &Isometry3<f64>,
        time: f64,
        out: &mut RgbImage,
    ) -> Result<(), PlantError> {
        self.render_with(world, w_t_c, time, out, false)
    }

    /// The reference ray caster (the renderer before the rasterizer: one
    /// ray per pixel centre, or n x n with `supersampling` n; no
    /// anti-aliasing at n = 1).
    pub fn render_reference(
        &self,
        world: &World,
        w_t_c: &Isometry3<f64>,
        time: f64,
        out: &mut RgbImage,
    ) -> Result<(), PlantError> {
        self.render_with(world, w_t_c, time, out, true)
    }

    fn render_with(
        &self,
        world: &World,
        w_t_c: &Isometry3<f64>,
        time: f64,
        out: &mut RgbImage,
        reference: bool,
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
        let height = cam.height as usize;
        let width = cam.width as usize;
        let threads = self
            .threads
            .map_or_else(|| render_threads(height), |t| t.clamp(1, (height / 32).max(1)));
        let reference = reference || std::env::var_os("DEEP_IBVS_RENDERER").is_some_and(|v| v == "reference");
        let scene = if reference || cfg.supersampling > 1 {
            None
        } else {
            raster::Scene::new(world, cfg, w_t_c, time)
        };
        if let Some(scene) = &scene {
            shade_in_parallel(&mut out.data, width, height, threads, |first, lines| {
                scene.shade_rows(first, lines)
            });
        } else {
            let frame = reference::Frame::new(world, cfg, w_t_c, time);
            if cfg.supersampling > 1 {
                reference::shade_supersampled(&frame, w_t_c, cfg.supersampling, &mut out.data);
            } else {
                shade_in_parallel(&mut out.data, width, height, threads, |first, lines| {
                    reference::shade_rows(&frame, w_t_c, first, lines)
                });
            }
        }
        if cfg.apply_effects {
            apply_image_effects(&world.effects, time, out);
        }
        Ok(())
    }
}

/// Rows per band of [`shade_in_parallel`]: small enough that the threads
/// share a frame whose parts differ in cost (the print, an occluder, a
/// light spot in one half), large enough to keep each thread's rows
/// together in cache. Dealing bands in turn instead of one block of rows
/// per thread took the occlusion, illumination and markers worlds' frames
/// from 1.5-2.4 ms to 1.0-1.3 ms on 2 threads.
const BAND_ROWS: usize = 16;

/// Shades the image's rows on `threads` threads (rows are independent),
/// one of them the caller's: bands of [`BAND_ROWS`] dealt out in turn, so
/// that each thread gets rows from the whole frame. The other threads are
/// a pool kept across frames ([`shading_crew`]): a thread started and
/// ended per frame, even on a small stack, cost the simulator 7 % of its
/// time. Without a pool (the system refused its threads) the caller
/// shades every row.
fn shade_in_parallel(
    data: &mut [u8],
    width: usize,
    height: usize,
    threads: usize,
    shade: impl Fn(usize, &mut [u8]) + Sync,
) {
    if threads <= 1 || height <= BAND_ROWS {
        shade(0, data);
        return;
    }
    type Hand<'d> = Vec<(usize, &'d mut [u8])>;
    let mut dealt: Vec<Hand<'_>> = (0..threads).map(|_| Vec::new()).collect();
    for (k, rows) in data.chunks_mut(BAND_ROWS * width * 3).enumerate() {
        dealt[k % threads].push((k * BAND_ROWS, rows));
    }
    let shade_hand = |hand: Hand<'_>| {
        for (first, rows) in hand {
            shade(first, rows);
        }
    };
    let mut hands = dealt.into_iter();
    let own = hands.next().unwrap_or_default();
    let Some(crew) = shading_crew(threads - 1) else {
        hands.chain(std::iter::once(own)).for_each(shade_hand);
        return;
    };
    let shade_hand = &shade_hand;
    crew.in_place_scope(|scope| {
        for hand in hands {
            scope.spawn(move |_| shade_hand(hand));
        }
        shade_hand(own);
    });
}

/// The pool of `helpers` shading threads beside the caller's, built on
/// first use and kept for the process (one per count asked for); `None`
/// when the system refuses the threads.
fn shading_crew(helpers: usize) -> Option<std::sync::Arc<rayon::ThreadPool>> {
    use std::sync::{Arc, Mutex, OnceLock};
    type Crews = Mutex<Vec<(usize, Arc<rayon::ThreadPool>)>>;
    static CREWS: OnceLock<Crews> = OnceLock::new();
    let mut crews = CREWS.get_or_init(|| Mutex::new(Vec::new())).lock().ok()?;
    if let Some((_, crew)) = crews.iter().find(|(n, _)| *n == helpers) {
        return Some(crew.clone());
    }
    let crew = rayon::ThreadPoolBuilder::new()
        .num_threads(helpers)
        .thread_name(|k| format!("shade-{k}"))
        .build()
        .ok()
        .map(Arc::new)?;
    crews.push((helpers, crew.clone()));
    Some(crew)
}

/// The cores available, asked once: the answer reads the process's
/// cgroup files, a cost per frame otherwise.
fn available_cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// How many threads to shade with: the cores available (overridable with
/// `DEEP_IBVS_RENDER_THREADS`, e.g. 1 when sweeps already use every core),
/// at most one per 32 rows.
pub fn render_threads(rows: usize) -> usize {
    let available = available_cores();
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

/// Renders one frame with the reference ray caster (the renderer before the
/// rasterizer) and the default configuration for `camera`.
pub fn render_reference(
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
    .render_reference(world, w_t_c, time, out)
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
    use nalgebra::{Point2, Point3, Translation3, UnitQuaternion};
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

    fn small_camera() -> PinholeCamera {
        PinholeCamera::new(160, 120, 115.5, 115.5, 80.0, 60.0).unwrap_or_default()
    }

    fn render_cfg(cfg: RenderConfig, world: &World, pose: &Isometry3<f64>, time: f64, reference: bool) -> RgbImage {
        let mut img = RgbImage::new(1, 1);
        let r = Renderer::new(cfg);
        let res = if reference {
            r.render_reference(world, pose, time, &mut img)
        } else {
            r.render(world, pose, time, &mut img)
        };
        res.unwrap_or_else(|e| panic!("{e}"));
        img
    }

    /// Per-pixel largest channel difference.
    fn channel_diffs(a: &RgbImage, b: &RgbImage) -> Vec<u8> {
        a.data
            .chunks_exact(3)
            .zip(b.data.chunks_exact(3))
            .map(|(p, q)| p.iter().zip(q).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0))
            .collect()
    }

    /// Pixels within `r` px of a pixel where the reference changes by more
    /// than `jump` (in any channel) from its neighbour: the edges, and
    /// sharp print detail.
    fn near_edges(img: &RgbImage, jump: u8, r: i64) -> Vec<bool> {
        let (w, h) = (img.width as i64, img.height as i64);
        let at = |x: i64, y: i64| {
            let i = ((y * w + x) * 3) as usize;
            [img.data[i], img.data[i + 1], img.data[i + 2]]
        };
        let mut edge = vec![false; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let c = at(x, y);
                let big = |o: [u8; 3]| c.iter().zip(&o).any(|(p, q)| p.abs_diff(*q) > jump);
                if (x + 1 < w && big(at(x + 1, y))) || (y + 1 < h && big(at(x, y + 1))) {
                    edge[(y * w + x) as usize] = true;
                }
            }
        }
        let mut near = vec![false; edge.len()];
        for y in 0..h {
            for x in 0..w {
                if edge[(y * w + x) as usize] {
                    for yy in (y - r).max(0)..=(y + r).min(h - 1) {
                        for xx in (x - r).max(0)..=(x + r).min(w - 1) {
                            near[(yy * w + xx) as usize] = true;
                        }
                    }
                }
            }
        }
        near
    }

    #[test]
    fn rasterizer_agrees_with_the_reference_away_from_edges() {
        let cfg = RenderConfig::default();
        let poses = [
            ("goal", goal()),
            ("start", start()),
            ("tilted", camera_at(0.4, -1.4, 1.3, PI / 2.0 + 0.35)),
        ];
        for kind in WorldKind::ALL {
            let world = World::new(kind);
            for (name, pose) in &poses {
                let a = render_cfg(cfg, &world, pose, 4.0, false);
                let b = render_cfg(cfg, &world, pose, 4.0, true);
                let near = near_edges(&b, 40, 2);
                let d = channel_diffs(&a, &b);
                let (mut n, mut sum, mut over) = (0usize, 0u64, 0usize);
                for (dd, nr) in d.iter().zip(&near) {
                    if !nr {
                        n += 1;
                        sum += *dd as u64;
                        over += (*dd > 4) as usize;
                    }
                }
                let mean = sum as f64 / n.max(1) as f64;
                let share = over as f64 / n.max(1) as f64;
                assert!(n > 100_000, "{kind} {name}: only {n} pixels away from edges");
                assert!(mean < 0.3, "{kind} {name}: mean difference {mean:.3}");
                assert!(
                    share < 0.003,
                    "{kind} {name}: {:.3} % of pixels differ by > 4",
                    share * 100.0
                );
            }
        }
    }

    /// A world of flat colours (the print dark, wall and floor light) so
    /// that every difference between renderers is a geometric edge, not
    /// texture detail at another mip level.
    fn flat_world(kind: WorldKind) -> World {
        let flat = |rgb: [u8; 3]| {
            let mut img = RgbImage::new(8, 8);
            for y in 0..8 {
                for x in 0..8 {
                    img.put(x, y, rgb);
                }
            }
            std::sync::Arc::new(crate::plant::texture::Texture::new(
                img,
                crate::plant::texture::Wrap::Repeat,
            ))
        };
        let mut world = World::new(kind);
        world.wall.texture = flat([205, 200, 190]);
        world.floor.texture = flat([120, 110, 100]);
        for (i, d) in world.decals.iter_mut().enumerate() {
            d.texture = flat(if i == 0 { [30, 40, 70] } else { [90, 20, 20] });
        }
        world
    }

    #[test]
    fn edges_match_a_supersampled_reference() {
        // The box-filtered image: the reference at 8 x 8 rays per pixel,
        // averaged over four renders shifted by +-1/32 px (a 16 x 16 grid
        // of rays per pixel, so a straight edge's coverage is within 1/32).
        let cam = small_camera();
        let plain = RenderConfig {
            camera: cam,
            ..RenderConfig::default()
        };
        let truth_of = |world: &World, pose: &Isometry3<f64>, time: f64| {
            let mut sum = vec![0.0f64; (cam.width * cam.height * 3) as usize];
            for (dx, dy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                let mut shifted = cam;
                shifted.cx += dx / 32.0;
                shifted.cy += dy / 32.0;
                let cfg = RenderConfig {
                    camera: shifted,
                    supersampling: 8,
                    ..plain
                };
                for (s, v) in sum.iter_mut().zip(&render_cfg(cfg, world, pose, time, true).data) {
                    *s += *v as f64 / 4.0;
                }
            }
            sum
        };
        let diffs = |img: &RgbImage, truth: &[f64]| -> Vec<f64> {
            img.data
                .chunks_exact(3)
                .zip(truth.chunks_exact(3))
                .map(|(p, q)| p.iter().zip(q).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max))
                .collect()
        };
        for (kind, time) in [
            (WorldKind::Ideal, 0.0),
            (WorldKind::Occlusion, 4.0),
            (WorldKind::Clutter, 0.0),
        ] {
            let world = flat_world(kind);
            for pose in [
                goal(),
                camera_at(0.2, -1.1, 1.15, PI / 2.0 + 0.2),
                camera_at(-0.3, -1.6, 0.6, PI / 2.0 - 0.4),
            ] {
                let truth = truth_of(&world, &pose, time);
                let d_raster = diffs(&render_cfg(plain, &world, &pose, time, false), &truth);
                let d_aliased = diffs(&render_cfg(plain, &world, &pose, time, true), &truth);
                // The edge pixels: where one ray per pixel is far off.
                let edges: Vec<usize> = (0..d_aliased.len()).filter(|&i| d_aliased[i] > 20.0).collect();
                assert!(edges.len() > 50, "{kind}: only {} edge pixels", edges.len());
                let mean = |d: &[f64]| edges.iter().map(|&i| d[i]).sum::<f64>() / edges.len() as f64;
                let (ma, mr) = (mean(&d_aliased), mean(&d_raster));
                let worst = edges.iter().map(|&i| d_raster[i]).fold(0.0, f64::max);
                assert!(
                    mr < 0.1 * ma && mr < 4.0,
                    "{kind}: edge error {mr:.2} (one ray per pixel: {ma:.1})"
                );
                assert!(worst < 12.0, "{kind}: worst edge pixel off by {worst:.1}");
                // And everywhere (smooth shading elsewhere).
                let all = d_raster.iter().sum::<f64>() / d_raster.len() as f64;
                eprintln!(
                    "{kind} at {:?}: {} edge pixels off by {mr:.2} on average, at most {worst:.1} (one ray per pixel: \
                     {ma:.1}); all pixels {all:.2}",
                    pose.translation.vector.as_slice(),
                    edges.len()
                );
                assert!(all < 0.8, "{kind}: mean difference {all:.2}");
            }
        }
    }

    #[test]
    fn a_subpixel_shift_moves_an_edge_pixel_monotonically() {
        // The camera slides right in steps of 1/8 px (at the print's depth)
        // so the print's left edge (dark on the light wall) slides left
        // by 2 px, across a pixel: the pixel's value must pass through
        // intermediate values in order, where the reference jumps.
        let world = flat_world(WorldKind::Ideal);
        let cam = PinholeCamera::paper();
        let depth = 0.8;
        let step = depth / cam.fx / 8.0;
        let steps = 16;
        let lum_at = |reference: bool, k: usize| {
            let pose = camera_at(k as f64 * step, -0.8, 1.0, PI / 2.0);
            let img = render_cfg(RenderConfig::default(), &world, &pose, 0.0, reference);
            // At the goal the edge (x = -0.15 m) is at column 221.0 +- 0.5
            // px (the mount is 0.1 m ahead of the base).
            (0..3)
                .map(|dx| lum(img.get(220 + dx, 240).unwrap_or_default()))
                .collect::<Vec<_>>()
        };
        let raster: Vec<Vec<u32>> = (0..=steps).map(|k| lum_at(false, k)).collect();
        let reference: Vec<Vec<u32>> = (0..=steps).map(|k| lum_at(true, k)).collect();
        // The column the edge crosses: the one whose value changes most.
        let col = (0..3)
            .max_by_key(|&c| raster[0][c].abs_diff(raster[steps][c]))
            .unwrap_or(1);
        let raster: Vec<u32> = raster.iter().map(|v| v[col]).collect();
        let reference: Vec<u32> = reference.iter().map(|v| v[col]).collect();
        let rising = raster[steps] > raster[0];
        for w in raster.windows(2) {
            let ok = if rising { w[1] + 1 >= w[0] } else { w[1] <= w[0] + 1 };
            assert!(ok, "not monotonic: {raster:?}");
        }
        assert!(raster[0].abs_diff(raster[steps]) > 200, "{raster:?}");
        let (lo, hi) = (raster[0].min(raster[steps]) + 15, raster[0].max(raster[steps]) - 15);
        let between = raster.iter().filter(|&&v| v > lo && v < hi).count();
        assert!(between >= 6, "too few intermediate values: {raster:?}");
        let between_ref = reference.iter().filter(|&&v| v > lo && v < hi).count();
        assert!(
            between_ref == 0,
            "the reference was not expected to anti-alias: {reference:?}"
        );
    }

    #[test]
    fn every_row_is_shaded_once_at_its_own_index_on_any_number_of_threads() {
        let (width, height) = (3usize, 4 * BAND_ROWS + 5);
        for threads in 1..=5 {
            let mut data = vec![0u8; width * height * 3];
            let calls = std::sync::atomic::AtomicUsize::new(0);
            shade_in_parallel(&mut data, width, height, threads, |first, lines| {
                calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                for (i, row) in lines.chunks_exact_mut(width * 3).enumerate() {
                    for px in row.iter_mut() {
                        // Each row marks itself; a second visit shows.
                        *px = px.wrapping_add((first + i) as u8 + 1);
                    }
                }
            });
            for (row, bytes) in data.chunks_exact(width * 3).enumerate() {
                assert!(
                    bytes.iter().all(|&b| b == row as u8 + 1),
                    "{threads} threads, row {row}: {bytes:?}"
                );
            }
            let bands = height.div_ceil(BAND_ROWS);
            let expected = if threads == 1 { 1 } else { bands };
            assert_eq!(calls.into_inner(), expected, "{threads} threads");
        }
    }

    #[test]
    fn threads_do_not_change_the_image() {
        let world = World::new(WorldKind::Clutter);
        let cfg = RenderConfig::default();
        let mut a = RgbImage::new(1, 1);
        let mut b = RgbImage::new(1, 1);
        Renderer::new(cfg)
            .with_threads(1)
            .render(&world, &start(), 1.0, &mut a)
            .unwrap_or_else(|e| panic!("{e}"));
        Renderer::new(cfg)
            .with_threads(3)
            .render(&world, &start(), 1.0, &mut b)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(a, b);
    }

    #[test]
    fn poses_the_rasterizer_leaves_alone_render_as_the_reference() {
        let world = World::new(WorldKind::Occlusion);
        let cfg = RenderConfig {
            camera: small_camera(),
            ..RenderConfig::default()
        };
        let inside_box = {
            // The camera is 0.1 m ahead of the base (along +y here).
            let c = world.occluder.map(|o| o.center_at(0.0)).unwrap_or_else(Point3::origin);
            camera_at(c.x, c.y - 0.1, c.z, PI / 2.0)
        };
        for pose in [
            camera_at(0.0, 0.5, 1.0, PI / 2.0),
            camera_at(0.0, -1.0, -0.5, 0.0),
            inside_box,
        ] {
            let a = render_cfg(cfg, &world, &pose, 0.0, false);
            let b = render_cfg(cfg, &world, &pose, 0.0, true);
            assert_eq!(a, b);
        }
    }

    #[test]
    fn world_features_show_in_the_rasterized_frame() {
        let cam = PinholeCamera::paper();
        let at = |kind: WorldKind, time: f64| {
            let mut img = RgbImage::new(1, 1);
            render(&World::new(kind), &cam, &goal(), time, &mut img).unwrap_or_else(|e| panic!("{e}"));
            img
        };
        let ideal = at(WorldKind::Ideal, 0.0);
        // The occluder: a dark brown box in front of the print's top edge
        // at some time of its swing.
        let occluded = (0..20).any(|i| {
            let img = at(WorldKind::Occlusion, i as f64);
            img.data
                .chunks_exact(3)
                .filter(|p| p[0] as i32 > p[2] as i32 + 12 && p[0] < 110 && p[1] < 90)
                .count()
                > 1500
        });
        assert!(occluded, "no occluder pixels");
        // The hotspot: a patch near white.
        let hot = at(WorldKind::Illumination, 0.0);
        let bright = |img: &RgbImage| img.data.chunks_exact(3).filter(|p| p.iter().all(|&c| c >= 250)).count();
        assert!(
            bright(&hot) > 2000 && bright(&hot) > 10 * bright(&ideal).max(1),
            "{}",
            bright(&hot)
        );
        // Brick: strong red-dominant pixels around the print.
        let brick = at(WorldKind::Background, 0.0);
        let reddish = |img: &RgbImage| {
            img.data
                .chunks_exact(3)
                .filter(|p| p[0] as i32 > p[2] as i32 + 40)
                .count()
        };
        assert!(
            reddish(&brick) > reddish(&ideal) + 100_000,
            "{} vs {}",
            reddish(&brick),
            reddish(&ideal)
        );
        // Markers: black squares on the light wall.
        let markers = at(WorldKind::Markers, 0.0);
        let black = |img: &RgbImage| img.data.chunks_exact(3).filter(|p| p.iter().all(|&c| c < 50)).count();
        assert!(
            black(&markers) > black(&ideal) + 3000,
            "{} vs {}",
            black(&markers),
            black(&ideal)
        );
        // Clutter: many pixels differ from the plain wall.
        let clutter = at(WorldKind::Clutter, 0.0);
        let changed = channel_diffs(&clutter, &ideal).iter().filter(|&&d| d > 30).count();
        assert!(changed > 30_000, "{changed}");
    }

    #[test]
    fn supersampling_renders_close_to_single_sample() {
        let world = World::new(WorldKind::Ideal);
        let cfg = RenderConfig {
            camera: small_camera(),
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
