//! The simulated worlds: a wall (plane y = 0, facing -y) carrying the target
//! print and, per world, distractors, an occluder, lighting and image
//! effects. The six kinds are the paper's five test worlds plus the markers
//! world of the authors' earlier work.
//!
//! A world is plain data: the renderer ([`super::render`](mod@super::render)) and the
//! visibility test read it, nothing mutates it, so it can be shared between
//! threads and cloned cheaply (textures are behind `Arc`).

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;
use std::sync::{Arc, OnceLock};

use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::texgen;
use super::texture::{Texture, Wrap};
use super::PlantError;
use crate::ibvs::camera::PinholeCamera;
pub use crate::ibvs::target::TargetGeometry;

/// Which test world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WorldKind {
    /// The target alone on a plain light wall.
    Ideal,
    /// A dark box moving slowly in front of the target, hiding a corner at
    /// times.
    Occlusion,
    /// Over-exposure, low contrast and a moving specular hotspot.
    Illumination,
    /// AR-tag-like markers around the target.
    Markers,
    /// Other prints of the target's size around it, one a look-alike.
    Clutter,
    /// A brick wall behind the target (the paper's failure case).
    Background,
}

impl WorldKind {
    /// Every kind, in the paper's order (markers last but one).
    pub const ALL: [WorldKind; 6] = [
        WorldKind::Ideal,
        WorldKind::Occlusion,
        WorldKind::Illumination,
        WorldKind::Markers,
        WorldKind::Clutter,
        WorldKind::Background,
    ];

    /// The lowercase name used on command lines and in file names.
    pub fn as_str(&self) -> &'static str {
        match self {
            WorldKind::Ideal => "ideal",
            WorldKind::Occlusion => "occlusion",
            WorldKind::Illumination => "illumination",
            WorldKind::Markers => "markers",
            WorldKind::Clutter => "clutter",
            WorldKind::Background => "background",
        }
    }
}

impl fmt::Display for WorldKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for WorldKind {
    type Err = PlantError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim().to_ascii_lowercase();
        WorldKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or(PlantError::UnknownName {
                what: "world",
                name: s,
                expected: "ideal, occlusion, illumination, markers, clutter, background",
            })
    }
}

/// What a decal is, for labelling datasets and debugging.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DecalKind {
    Target,
    Marker(u32),
    Poster(u32),
    Lookalike,
}

/// A textured rectangle on the wall plane (y = 0). The texture's top-left
/// is at (x_min, z_max), its u axis along +x and v axis along -z.
#[derive(Debug, Clone)]
pub struct Decal {
    pub kind: DecalKind,
    /// Centre on the wall: (x, z), m.
    pub center: [f64; 2],
    /// Width (x) and height (z), m.
    pub size: [f64; 2],
    pub texture: Arc<Texture>,
}

impl Decal {
    /// Whether the wall point (x, z) is on the decal.
    pub fn contains(&self, x: f64, z: f64) -> bool {
        (x - self.center[0]).abs() <= self.size[0] / 2.0 && (z - self.center[1]).abs() <= self.size[1] / 2.0
    }

    fn overlaps(&self, other: &Decal, gap: f64) -> bool {
        (self.center[0] - other.center[0]).abs() < (self.size[0] + other.size[0]) / 2.0 + gap
            && (self.center[1] - other.center[1]).abs() < (self.size[1] + other.size[1]) / 2.0 + gap
    }
}

/// Finish of the wall behind the decals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WallFinish {
    Plain,
    Brick,
}

/// The wall: a finite rectangle of the plane y = 0 (|x| <= half_width,
/// 0 <= z <= height), tiled with a texture.
#[derive(Debug, Clone)]
pub struct WallSurface {
    pub finish: WallFinish,
    pub texture: Arc<Texture>,
    /// Physical size of one texture tile, m.
    pub tile_metres: f64,
    /// Offset of the tiling along x and z, m (randomized variants shift it).
    pub tile_offset: [f64; 2],
    /// Multiplicative colour tint.
    pub tint: [f32; 3],
    pub half_width: f64,
    pub height: f64,
}

/// The floor, the plane z = 0 in front of the wall (y <= 0).
#[derive(Debug, Clone)]
pub struct FloorSurface {
    pub texture: Arc<Texture>,
    pub tile_metres: f64,
    pub tint: [f32; 3],
}

/// An axis-aligned box in front of the wall moving periodically:
/// `center(t) = base + (ax sin(w t + phase), 0, az cos(w t + phase))`
/// with `w = 2 pi / period`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Occluder {
    #[serde(with = "crate::ibvs::serde_na::point3")]
    pub base_center: Point3<f64>,
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub half_extents: Vector3<f64>,
    /// Motion amplitude along x and z, m.
    pub amplitude: [f64; 2],
    /// Period of the motion, s.
    pub period: f64,
    /// Phase at t = 0, rad.
    pub phase: f64,
    /// Albedo in 0..255.
    pub color: [f32; 3],
}

impl Occluder {
    /// Centre of the box at time `t` (s).
    pub fn center_at(&self, t: f64) -> Point3<f64> {
        let period = if self.period.is_finite() && self.period > 0.0 {
            self.period
        } else {
            1.0
        };
        let t = if t.is_finite() { t } else { 0.0 };
        let a = 2.0 * PI * t / period + self.phase;
        self.base_center + Vector3::new(self.amplitude[0] * a.sin(), 0.0, self.amplitude[1] * a.cos())
    }

    /// The box's (min, max) corners at time `t`.
    pub fn bounds_at(&self, t: f64) -> (Point3<f64>, Point3<f64>) {
        let c = self.center_at(t);
        (c - self.half_extents, c + self.half_extents)
    }
}

/// Slab test of the ray `o + t d` against the box [lo, hi]: the entry
/// distance (0 when `o` is inside) and the outward normal of the entry face.
pub fn ray_box(o: &Point3<f64>, d: &Vector3<f64>, lo: &Point3<f64>, hi: &Point3<f64>) -> Option<(f64, Vector3<f64>)> {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    let mut axis = 0usize;
    let mut sign = -1.0;
    for i in 0..3 {
        if d[i].abs() < 1e-15 {
            if o[i] < lo[i] || o[i] > hi[i] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[i];
        let (t0, t1) = ((lo[i] - o[i]) * inv, (hi[i] - o[i]) * inv);
        let (ta, tb) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
        if ta > t_near {
            t_near = ta;
            axis = i;
            sign = if d[i] > 0.0 { -1.0 } else { 1.0 };
        }
        t_far = t_far.min(tb);
        if t_near > t_far {
            return None;
        }
    }
    if t_far < 0.0 {
        return None;
    }
    let mut n = Vector3::zeros();
    n[axis] = sign;
    Some((t_near.max(0.0), n))
}

/// A specular hotspot on the wall: the mirror image of the light as seen
/// from the camera, a Gaussian blob of `sigma` metres adding `intensity`
/// (0..255 units) of white.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Specular {
    pub intensity: f32,
    pub sigma: f64,
}

/// A point light plus ambient light. Colour = albedo * tint * (ambient +
/// diffuse * cos(incidence) * attenuation) (+ the specular blob).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    pub ambient: f32,
    pub diffuse: f32,
    /// Attenuation 1 / (1 + k d^2).
    pub attenuation: f32,
    #[serde(with = "crate::ibvs::serde_na::point3")]
    pub light_position: Point3<f64>,
    /// The light drifts by `light_drift * sin(2 pi t / drift_period)`.
    #[serde(with = "crate::ibvs::serde_na::vec3")]
    pub light_drift: Vector3<f64>,
    pub drift_period: f64,
    pub specular: Option<Specular>,
}

impl Default for Lighting {
    /// Soft room lighting: a ceiling light up and to the right of the
    /// drone's start; the wall renders at about its texture's brightness
    /// with a gentle gradient.
    fn default() -> Self {
        Self {
            ambient: 0.65,
            diffuse: 0.55,
            attenuation: 0.02,
            light_position: Point3::new(0.5, -3.0, 2.8),
            light_drift: Vector3::zeros(),
            drift_period: 30.0,
            specular: None,
        }
    }
}

impl Lighting {
    /// The light's position at time `t`.
    pub fn light_at(&self, t: f64) -> Point3<f64> {
        if self.drift_period > 0.0 && t.is_finite() {
            self.light_position + self.light_drift * (2.0 * PI * t / self.drift_period).sin()
        } else {
            self.light_position
        }
    }
}

/// Camera-side post-processing: `v' = (pivot + contrast (v - pivot)) *
/// exposure(t) + brightness`, clipped, with `exposure(t) = exposure * (1 +
/// exposure_wobble sin(2 pi t / wobble_period))` (auto-exposure hunting).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageEffects {
    pub exposure: f32,
    pub exposure_wobble: f32,
    pub wobble_period: f64,
    pub contrast: f32,
    pub contrast_pivot: f32,
    pub brightness: f32,
}

impl Default for ImageEffects {
    /// The identity.
    fn default() -> Self {
        Self {
            exposure: 1.0,
            exposure_wobble: 0.0,
            wobble_period: 17.0,
            contrast: 1.0,
            contrast_pivot: 128.0,
            brightness: 0.0,
        }
    }
}

impl ImageEffects {
    /// Exposure at time `t`.
    pub fn exposure_at(&self, t: f64) -> f32 {
        if self.exposure_wobble != 0.0 && self.wobble_period > 0.0 && t.is_finite() {
            self.exposure * (1.0 + self.exposure_wobble * (2.0 * PI * t / self.wobble_period).sin() as f32)
        } else {
            self.exposure
        }
    }

    /// Whether the effects leave every pixel unchanged.
    pub fn is_identity(&self) -> bool {
        self.exposure == 1.0 && self.exposure_wobble == 0.0 && self.contrast == 1.0 && self.brightness == 0.0
    }
}

/// One simulated world.
#[derive(Debug, Clone)]
pub struct World {
    pub kind: WorldKind,
    /// `None` for the canonical layout, `Some(seed)` for a randomized one.
    pub seed: Option<u64>,
    pub target: TargetGeometry,
    pub wall: WallSurface,
    pub floor: FloorSurface,
    /// Textured rectangles on the wall; the target is `decals[0]`.
    pub decals: Vec<Decal>,
    pub occluder: Option<Occluder>,
    pub lighting: Lighting,
    pub effects: ImageEffects,
    /// Colour of whatever a ray sees beyond the wall and floor: (horizon,
    /// zenith), 0..255.
    pub backdrop: [[f32; 3]; 2],
}

fn cached_texture(
    cell: &'static OnceLock<Arc<Texture>>,
    make: fn() -> crate::image::RgbImage,
    wrap: Wrap,
) -> Arc<Texture> {
    Texture::cached(cell, || Texture::new(make(), wrap))
}

fn target_tex() -> Arc<Texture> {
    static C: OnceLock<Arc<Texture>> = OnceLock::new();
    Texture::cached(&C, || Texture::new(texgen::target_texture(), Wrap::Clamp))
}

fn lookalike_tex() -> Arc<Texture> {
    static C: OnceLock<Arc<Texture>> = OnceLock::new();
    cached_texture(&C, texgen::generate_lookalike_texture, Wrap::Clamp)
}

fn plain_wall_tex() -> Arc<Texture> {
    static C: OnceLock<Arc<Texture>> = OnceLock::new();
    cached_texture(&C, texgen::generate_plain_wall_texture, Wrap::Repeat)
}

fn brick_tex() -> Arc<Texture> {
    static C: OnceLock<Arc<Texture>> = OnceLock::new();
    cached_texture(&C, texgen::generate_brick_texture, Wrap::Repeat)
}

fn floor_tex() -> Arc<Texture> {
    static C: OnceLock<Arc<Texture>> = OnceLock::new();
    cached_texture(&C, texgen::generate_floor_texture, Wrap::Repeat)
}

/// Number of distinct poster designs.
const POSTER_DESIGNS: usize = 5;

fn poster_tex(i: u32) -> Arc<Texture> {
    static C: OnceLock<Vec<Arc<Texture>>> = OnceLock::new();
    let all = C.get_or_init(|| {
        (0..POSTER_DESIGNS as u32)
            .map(|k| Arc::new(Texture::new(texgen::generate_poster_texture(k), Wrap::Clamp)))
            .collect()
    });
    Arc::clone(&all[i as usize % all.len()])
}

fn marker_tex(id: u32) -> Arc<Texture> {
    // Marker textures are tiny; no need to cache them.
    Arc::new(Texture::new(texgen::generate_marker_texture(id), Wrap::Clamp))
}

/// Side of a marker decal including its white margin, m (the black square
/// is 6/8 of it: 0.09 m).
pub const MARKER_SIZE: f64 = 0.12;

impl World {
    /// The canonical (hand-laid-out, deterministic) world of this kind.
    pub fn new(kind: WorldKind) -> Self {
        Self::build(kind, None)
    }

    /// A randomized variant for dataset generation: the same ingredients
    /// with jittered layout, tints, lighting and motion phases, fully
    /// determined by `(kind, seed)`. The target itself never moves.
    pub fn with_seed(kind: WorldKind, seed: u64) -> Self {
        Self::build(kind, Some(seed))
    }

    fn build(kind: WorldKind, seed: Option<u64>) -> Self {
        // The draw order below (wall, lighting, then the kind's extras) is
        // what makes `with_seed` reproducible: do not reorder the calls.
        let mut j = Jitter::for_world(kind, seed);
        let target = TargetGeometry::default();
        let wall = wall_surface(kind, &mut j);
        let floor = FloorSurface {
            texture: floor_tex(),
            tile_metres: texgen::FLOOR_TILE_METRES,
            tint: [1.0; 3],
        };
        let mut lighting = room_lighting(&mut j);
        let mut decals = vec![target_decal(&target)];
        let mut occluder = None;
        let mut effects = ImageEffects::default();
        match kind {
            WorldKind::Ideal | WorldKind::Background => {}
            WorldKind::Occlusion => occluder = Some(swinging_occluder(&mut j)),
            WorldKind::Illumination => {
                add_hotspot_light(&mut lighting, &mut j);
                effects = over_exposure(&mut j);
            }
            WorldKind::Markers => place_markers(&mut decals, &mut j),
            WorldKind::Clutter => place_clutter(&mut decals, &target, &mut j),
        }
        Self {
            kind,
            seed,
            target,
            wall,
            floor,
            decals,
            occluder,
            lighting,
            effects,
            backdrop: [[150.0, 158.0, 170.0], [95.0, 110.0, 135.0]],
        }
    }

    /// The target's corners in the camera optical frame, in the target's
    /// own order.
    pub fn target_corners_in_camera(&self, w_t_c: &Isometry3<f64>) -> [Point3<f64>; 4] {
        self.target.corners_in_camera(w_t_c)
    }

    /// For each target corner: projects into the image, lies in front of the
    /// camera, and no occluder is between it and the camera at `time`.
    pub fn corner_visibility(&self, w_t_c: &Isometry3<f64>, camera: &PinholeCamera, time: f64) -> [bool; 4] {
        let origin = Point3::from(w_t_c.translation.vector);
        let corners = self.target.corners_world();
        let bounds = self.occluder.map(|o| o.bounds_at(time));
        let mut out = [false; 4];
        for (i, pw) in corners.iter().enumerate() {
            let pc = w_t_c.inverse_transform_point(pw);
            let in_image = camera.project(&pc).is_some_and(|px| camera.contains(&px, 0.0));
            let hidden = bounds.is_some_and(|(lo, hi)| {
                let d = pw - origin;
                ray_box(&origin, &d, &lo, &hi).is_some_and(|(t, _)| t < 1.0 - 1e-9)
            });
            // A camera behind the wall sees the print's back: not visible.
            out[i] = in_image && !hidden && origin.y < 0.0;
        }
        out
    }
}

// ------------------------------------------------------------ world parts
//
// Each helper below builds one part of a world. Those taking a `Jitter`
// draw from it in the order written; `World::build` calls them in a fixed
// order, so a seed always gives the same world.

/// The wall: brick for the background world, plain paint otherwise, with
/// a jittered tint and tiling offset.
fn wall_surface(kind: WorldKind, j: &mut Jitter) -> WallSurface {
    let wall_tint = [
        j.f(1.0, 0.9, 1.08) as f32,
        j.f(1.0, 0.9, 1.08) as f32,
        j.f(1.0, 0.9, 1.08) as f32,
    ];
    let (finish, wall_texture, tile) = if kind == WorldKind::Background {
        (WallFinish::Brick, brick_tex(), texgen::BRICK_TILE_METRES)
    } else {
        (WallFinish::Plain, plain_wall_tex(), texgen::PLAIN_WALL_TILE_METRES)
    };
    // Brick courses are aligned so that a mortar joint does not run
    // exactly along the target's edges in the canonical world.
    let tile_offset = [j.f(0.03, 0.0, tile), j.f(0.02, 0.0, tile)];
    WallSurface {
        finish,
        texture: wall_texture,
        tile_metres: tile,
        tile_offset,
        tint: wall_tint,
        half_width: 4.0,
        height: 3.0,
    }
}

/// The default room light with a jittered ambient level and position.
fn room_lighting(j: &mut Jitter) -> Lighting {
    let mut lighting = Lighting {
        ambient: j.f(0.65, 0.5, 0.75) as f32,
        ..Lighting::default()
    };
    lighting.light_position += Vector3::new(j.f(0.0, -1.0, 1.0), j.f(0.0, -0.8, 0.8), j.f(0.0, -0.5, 0.3));
    lighting
}

/// The target print itself (always `decals[0]`).
fn target_decal(target: &TargetGeometry) -> Decal {
    Decal {
        kind: DecalKind::Target,
        center: [target.center.x, target.center.z],
        size: [target.width, target.height],
        texture: target_tex(),
    }
}

/// Occlusion world: a dark box 0.12 m wide swinging across the target's
/// top edge every 20 s, 0.15 m in front of the wall: at the extremes of
/// its swing it hides the TL or TR corner.
fn swinging_occluder(j: &mut Jitter) -> Occluder {
    Occluder {
        base_center: Point3::new(0.0, -0.15, 1.08),
        half_extents: Vector3::new(0.06, 0.05, 0.06),
        amplitude: [j.f(0.18, 0.14, 0.22), j.f(0.03, 0.0, 0.08)],
        period: j.f(20.0, 15.0, 25.0),
        phase: j.f(0.0, 0.0, 2.0 * PI),
        color: [70.0, 52.0, 40.0],
    }
}

/// Illumination world: a strong light near the drone's path. Its mirror
/// image puts a specular hotspot on or near the target along the whole
/// flight, drifting with a 30 s period.
fn add_hotspot_light(lighting: &mut Lighting, j: &mut Jitter) {
    lighting.ambient = j.f(0.45, 0.35, 0.55) as f32;
    lighting.diffuse = 0.7;
    lighting.light_position = Point3::new(j.f(0.4, 0.1, 0.6), j.f(-1.5, -2.0, -1.0), j.f(1.3, 1.0, 1.6));
    lighting.light_drift = Vector3::new(0.25, 0.0, 0.1);
    lighting.drift_period = 30.0;
    lighting.specular = Some(Specular {
        intensity: j.f(200.0, 140.0, 240.0) as f32,
        sigma: j.f(0.07, 0.05, 0.1),
    });
}

/// Illumination world: the camera is over-exposed with a washed-out (low)
/// contrast.
fn over_exposure(j: &mut Jitter) -> ImageEffects {
    ImageEffects {
        exposure: j.f(1.25, 1.15, 1.45) as f32,
        exposure_wobble: 0.08,
        wobble_period: 17.0,
        contrast: j.f(0.6, 0.45, 0.75) as f32,
        contrast_pivot: 128.0,
        brightness: 0.0,
    }
}

/// Markers world: six markers framing the target, like the authors'
/// earlier marker-based setup; all visible from the goal pose.
fn place_markers(decals: &mut Vec<Decal>, j: &mut Jitter) {
    let slots = [
        (-0.31, 1.13),
        (0.31, 1.13),
        (-0.31, 0.87),
        (0.31, 0.87),
        (-0.05, 1.22),
        (0.10, 0.78),
    ];
    for (i, (x, z)) in slots.iter().enumerate() {
        let id = j.index(i as u32 + 1, 1000);
        let d = Decal {
            kind: DecalKind::Marker(id),
            center: [x + j.f(0.0, -0.03, 0.03), z + j.f(0.0, -0.02, 0.02)],
            size: [MARKER_SIZE, MARKER_SIZE],
            texture: marker_tex(id),
        };
        push_if_clear(decals, d);
    }
}

/// Marks the look-alike in [`clutter_designs`].
const LOOKALIKE: u32 = u32::MAX;

/// Clutter world: which print goes in each of the five slots, the
/// look-alike ([`LOOKALIKE`]) or a poster design. Canonically the
/// look-alike sits in the first slot, right beside the target; a seed
/// shuffles the slots and picks the poster designs.
fn clutter_designs(j: &mut Jitter) -> Vec<u32> {
    let mut designs: Vec<u32> = vec![LOOKALIKE, 0, 1, 2, 3];
    for i in (1..designs.len()).rev() {
        let k = j.index(i as u32, i as u32 + 1) as usize;
        designs.swap(i, k);
    }
    for d in designs.iter_mut().filter(|d| **d != LOOKALIKE) {
        *d = j.index(*d, POSTER_DESIGNS as u32);
    }
    designs
}

/// Clutter world: five prints of the target's size around it, one of them
/// the look-alike.
fn place_clutter(decals: &mut Vec<Decal>, target: &TargetGeometry, j: &mut Jitter) {
    let slots = [(-0.40, 1.0), (0.40, 1.04), (0.0, 1.30), (-0.26, 0.70), (0.30, 0.72)];
    let designs = clutter_designs(j);
    for ((x, z), design) in slots.iter().zip(designs) {
        let (kind, texture) = if design == LOOKALIKE {
            (DecalKind::Lookalike, lookalike_tex())
        } else {
            (DecalKind::Poster(design), poster_tex(design))
        };
        let d = Decal {
            kind,
            center: [x + j.f(0.0, -0.04, 0.04), z + j.f(0.0, -0.03, 0.03)],
            size: [target.width, target.height],
            texture,
        };
        push_if_clear(decals, d);
    }
}

/// Draws the random parts of a seeded world; returns the canonical values
/// when there is no seed.
struct Jitter(Option<ChaCha8Rng>);

impl Jitter {
    /// The jitter of world `kind`: canonical values without a seed, else a
    /// ChaCha8 stream seeded from both the seed and the kind.
    fn for_world(kind: WorldKind, seed: Option<u64>) -> Self {
        Jitter(seed.map(|s| ChaCha8Rng::seed_from_u64(s ^ (kind as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))))
    }

    /// Uniform in [lo, hi] when randomized, `canonical` otherwise.
    fn f(&mut self, canonical: f64, lo: f64, hi: f64) -> f64 {
        match self.0.as_mut() {
            Some(r) if hi > lo => r.gen_range(lo..=hi),
            _ => canonical,
        }
    }

    /// Uniform in 0..n when randomized, `canonical` otherwise.
    fn index(&mut self, canonical: u32, n: u32) -> u32 {
        match self.0.as_mut() {
            Some(r) if n > 0 => r.gen_range(0..n),
            _ => canonical,
        }
    }
}

/// Adds `d` unless it would overlap a decal already placed (randomized
/// layouts must never cover the target).
fn push_if_clear(decals: &mut Vec<Decal>, d: Decal) {
    if !decals.iter().any(|o| o.overlaps(&d, 0.01)) {
        decals.push(d);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ibvs::camera::CameraMount;
    use nalgebra::{Translation3, UnitQuaternion};

    fn goal_camera() -> Isometry3<f64> {
        let w_t_b = Isometry3::from_parts(
            Translation3::new(0.0, -0.8, 1.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, PI / 2.0),
        );
        w_t_b * CameraMount::default().body_from_camera()
    }

    #[test]
    fn kinds_parse_and_print() {
        for k in WorldKind::ALL {
            assert_eq!(k.to_string().parse::<WorldKind>().ok(), Some(k));
        }
        assert!("mars".parse::<WorldKind>().is_err());
        assert_eq!("Clutter".parse::<WorldKind>().ok(), Some(WorldKind::Clutter));
    }

    #[test]
    fn corners_are_in_target_order() {
        let c = TargetGeometry::default().corners_world();
        assert_eq!(c[0], Point3::new(-0.15, 0.0, 1.10));
        assert_eq!(c[1], Point3::new(0.15, 0.0, 1.10));
        assert_eq!(c[2], Point3::new(0.15, 0.0, 0.90));
        assert_eq!(c[3], Point3::new(-0.15, 0.0, 0.90));
    }

    #[test]
    fn goal_view_is_centred() {
        let cam = PinholeCamera::paper();
        let w = World::new(WorldKind::Ideal);
        let pc = w.target_corners_in_camera(&goal_camera());
        let px: Vec<_> = pc.iter().filter_map(|p| cam.project(p)).collect();
        assert_eq!(px.len(), 4);
        for p in &px {
            assert!((221.0 - 0.5..=419.0 + 0.5).contains(&p.x), "u = {}", p.x);
            assert!((174.0 - 0.5..=306.0 + 0.5).contains(&p.y), "v = {}", p.y);
        }
        // TL is up-left in the image, BR down-right.
        assert!(px[0].x < px[1].x && px[0].y < px[3].y);
        assert!(px[2].x > px[3].x && px[2].y > px[1].y);
        assert_eq!(w.corner_visibility(&goal_camera(), &cam, 0.0), [true; 4]);
    }

    #[test]
    fn occluder_hides_a_corner_at_some_time() {
        let cam = PinholeCamera::paper();
        let w = World::new(WorldKind::Occlusion);
        let mut hidden_any = false;
        let mut all_visible_any = false;
        for i in 0..200 {
            let t = i as f64 * 0.1;
            let v = w.corner_visibility(&goal_camera(), &cam, t);
            hidden_any |= v.iter().any(|b| !b);
            all_visible_any |= v.iter().all(|b| *b);
        }
        assert!(hidden_any && all_visible_any);
    }

    #[test]
    fn seeded_worlds_are_reproducible_and_keep_the_target_clear() {
        for k in WorldKind::ALL {
            for s in 0..20 {
                let a = World::with_seed(k, s);
                let b = World::with_seed(k, s);
                assert_eq!(a.decals.len(), b.decals.len());
                for (da, db) in a.decals.iter().zip(&b.decals) {
                    assert_eq!(da.center, db.center);
                }
                assert_eq!(a.decals[0].kind, DecalKind::Target);
                for d in &a.decals[1..] {
                    assert!(!d.overlaps(&a.decals[0], 0.0));
                }
            }
        }
        assert_eq!(World::new(WorldKind::Markers).decals.len(), 7);
        assert_eq!(World::new(WorldKind::Clutter).decals.len(), 6);
    }

    #[test]
    fn ray_box_hits_and_misses() {
        let lo = Point3::new(-1.0, -1.0, -1.0);
        let hi = Point3::new(1.0, 1.0, 1.0);
        let o = Point3::new(0.0, -5.0, 0.0);
        let (t, n) = ray_box(&o, &Vector3::new(0.0, 1.0, 0.0), &lo, &hi).unwrap_or((f64::NAN, Vector3::zeros()));
        assert!((t - 4.0).abs() < 1e-12);
        assert_eq!(n, Vector3::new(0.0, -1.0, 0.0));
        assert!(ray_box(&o, &Vector3::new(0.0, -1.0, 0.0), &lo, &hi).is_none());
        assert!(ray_box(&o, &Vector3::new(1.0, 1.0, 0.0), &lo, &hi).is_none());
    }
}
