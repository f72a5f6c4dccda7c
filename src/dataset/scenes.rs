//! A second scene generator, independent of the plant's renderer: the
//! print (`models/target_print.png`) warped by a camera's homography onto
//! real photographs and plain walls, under lighting, occluders, clutter and
//! sensor artefacts the renderer never makes; and frames *without* the
//! print (uniform, noise, gradients, photographs, walls with posters, the
//! clutter world's look-alike) to measure false accepts.
//!
//! The photographs come from Debian packages and are split by package:
//! training draws only from [`PhotoSplit::Training`]'s packages, the
//! evaluation only from [`PhotoSplit::Evaluation`]'s (mate-backgrounds and
//! ukui-wallpapers are never trained on). A scene is a pure function of
//! (photo library, category, seed, index).

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2, Vector3};
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::augment::{box_blur, gaussian_noise, jpeg_round_trip, motion_blur};
use super::{camera_pose, sample_seed, DatasetError};
use crate::ibvs::camera::PinholeCamera;
use crate::ibvs::target::TargetGeometry;
use crate::ibvs::Corners;
use crate::image::RgbImage;

/// Which photographs a scene may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum PhotoSplit {
    /// gnome-backgrounds, plasma-workspace-wallpapers, lomiri-wallpapers.
    Training,
    /// mate-backgrounds and ukui-wallpapers: evaluation only.
    Evaluation,
}

impl PhotoSplit {
    /// The Debian packages whose images make up the split.
    pub fn packages(self) -> &'static [&'static str] {
        match self {
            PhotoSplit::Training => &["plasma-workspace-wallpapers", "lomiri-wallpapers", "gnome-backgrounds"],
            PhotoSplit::Evaluation => &["mate-backgrounds", "ukui-wallpapers"],
        }
    }

    fn other(self) -> PhotoSplit {
        match self {
            PhotoSplit::Training => PhotoSplit::Evaluation,
            PhotoSplit::Evaluation => PhotoSplit::Training,
        }
    }
}

/// The PNG and JPEG files a Debian package installed (none if it is not
/// installed).
fn package_images(package: &str) -> Vec<PathBuf> {
    let Ok(out) = std::process::Command::new("dpkg-query").args(["-L", package]).output() else {
        return Vec::new();
    };
    if !out.status.success() {
        return Vec::new();
    }
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(PathBuf::from)
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .filter(|p| p.is_file())
        .collect()
}

/// The photographs of a split: per package, its images (for a KDE
/// wallpaper folder, only its first landscape variant), sorted; no file
/// that the other split also lists.
pub fn photo_paths(split: PhotoSplit) -> Result<Vec<PathBuf>, DatasetError> {
    let other: std::collections::HashSet<PathBuf> = split
        .other()
        .packages()
        .iter()
        .flat_map(|p| package_images(p))
        .collect();
    let mut paths: Vec<PathBuf> = Vec::new();
    let mut seen_folders = std::collections::HashSet::new();
    for package in split.packages() {
        let mut images = package_images(package);
        images.sort();
        for p in images {
            if other.contains(&p) {
                continue;
            }
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
            if name.contains("screenshot") {
                continue;
            }
            // KDE wallpapers: NAME/contents/images/WxH.ext, several sizes
            // of one picture (and a dark variant): keep one landscape size.
            if let Some(folder) = p
                .ancestors()
                .nth(3)
                .filter(|_| p.to_string_lossy().contains("/contents/images"))
            {
                let landscape = name
                    .split(['x', '.'])
                    .take(2)
                    .map(|v| v.parse::<u32>().unwrap_or(0))
                    .collect::<Vec<_>>();
                let is_landscape = landscape.len() == 2 && landscape[0] >= landscape[1];
                if !is_landscape || !seen_folders.insert(folder.to_path_buf()) {
                    continue;
                }
            }
            paths.push(p);
        }
    }
    if paths.is_empty() {
        return Err(DatasetError::Config(format!(
            "no photographs for the {split:?} split: install the Debian packages {} (scripts/setup.sh does)",
            split.packages().join(", ")
        )));
    }
    Ok(paths)
}

/// Photographs loaded and scaled down to at most 960 px across.
#[derive(Debug, Clone)]
pub struct PhotoLibrary {
    pub split: PhotoSplit,
    pub photos: Vec<RgbImage>,
    pub paths: Vec<PathBuf>,
}

/// Area-resamples an RGB image to `tw` x `th`.
pub fn resize_area(src: &RgbImage, tw: u32, th: u32) -> RgbImage {
    let mut out = RgbImage::new(tw, th);
    let (sx, sy) = (src.width as f64 / tw as f64, src.height as f64 / th as f64);
    for ty in 0..th as usize {
        let (y0, y1) = (
            (ty as f64 * sy) as usize,
            (((ty + 1) as f64 * sy) as usize).max((ty as f64 * sy) as usize + 1),
        );
        for tx in 0..tw as usize {
            let (x0, x1) = (
                (tx as f64 * sx) as usize,
                (((tx + 1) as f64 * sx) as usize).max((tx as f64 * sx) as usize + 1),
            );
            let mut sum = [0u32; 3];
            let mut n = 0u32;
            for y in y0..y1.min(src.height as usize) {
                let row = &src.data[y * src.width as usize * 3..];
                for x in x0..x1.min(src.width as usize) {
                    for c in 0..3 {
                        sum[c] += row[x * 3 + c] as u32;
                    }
                    n += 1;
                }
            }
            let o = (ty * tw as usize + tx) * 3;
            for (d, s) in out.data[o..o + 3].iter_mut().zip(sum) {
                *d = (s / n.max(1)) as u8;
            }
        }
    }
    out
}

impl PhotoLibrary {
    /// Loads the split's photographs (at most `limit`, evenly spread over
    /// the sorted list), on every core.
    pub fn load(split: PhotoSplit, limit: Option<usize>) -> Result<Self, DatasetError> {
        let mut paths = photo_paths(split)?;
        if let Some(limit) = limit.filter(|l| *l > 0 && *l < paths.len()) {
            let n = paths.len();
            paths = (0..limit).map(|i| paths[i * n / limit].clone()).collect();
        }
        Self::from_paths(split, paths)
    }

    pub fn from_paths(split: PhotoSplit, paths: Vec<PathBuf>) -> Result<Self, DatasetError> {
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(paths.len().max(1));
        let loaded: Vec<Result<RgbImage, DatasetError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    let paths = &paths;
                    scope.spawn(move || {
                        (t..paths.len())
                            .step_by(threads)
                            .map(|i| (i, load_scaled(&paths[i], 960)))
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            let mut all: Vec<(usize, Result<RgbImage, DatasetError>)> = Vec::new();
            for h in handles {
                match h.join() {
                    Ok(v) => all.extend(v),
                    Err(_) => return vec![Err(DatasetError::Config("a photo loader panicked".into()))],
                }
            }
            all.sort_by_key(|(i, _)| *i);
            all.into_iter().map(|(_, r)| r).collect()
        });
        let photos = loaded.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(Self { split, photos, paths })
    }

    fn pick<'a>(&'a self, rng: &mut ChaCha8Rng) -> Option<&'a RgbImage> {
        (!self.photos.is_empty()).then(|| &self.photos[rng.gen_range(0..self.photos.len())])
    }
}

fn load_scaled(path: &Path, max_width: u32) -> Result<RgbImage, DatasetError> {
    let img = image::open(path)
        .map_err(|e| DatasetError::Config(format!("photograph {}: {e}", path.display())))?
        .to_rgb8();
    let src = RgbImage {
        width: img.width(),
        height: img.height(),
        data: img.into_raw(),
    };
    if src.width <= max_width {
        return Ok(src);
    }
    let th = (src.height as f64 * max_width as f64 / src.width as f64)
        .round()
        .max(1.0) as u32;
    Ok(resize_area(&src, max_width, th))
}

/// The scenes with the print.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum SceneCategory {
    /// A painted wall of a random colour (sometimes the border's green).
    PlainWall,
    /// A photograph behind the print.
    PhotoWall,
    /// Over-exposure and a hotspot.
    Bright,
    /// 15-35 % brightness, with the noise of a dark frame.
    Dark,
    /// A blob or a photo patch over one corner.
    Occluded,
    /// Photo patches of the print's size around it.
    Clutter,
    /// Blur, noise and JPEG at quality 25-40.
    Noisy,
}

impl std::fmt::Display for SceneCategory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self {
            SceneCategory::PlainWall => "plain_wall",
            SceneCategory::PhotoWall => "photo_wall",
            SceneCategory::Bright => "bright",
            SceneCategory::Dark => "dark",
            SceneCategory::Occluded => "occluded",
            SceneCategory::Clutter => "clutter",
            SceneCategory::Noisy => "noisy",
        };
        f.write_str(name)
    }
}

impl SceneCategory {
    pub const ALL: [SceneCategory; 7] = [
        SceneCategory::PlainWall,
        SceneCategory::PhotoWall,
        SceneCategory::Bright,
        SceneCategory::Dark,
        SceneCategory::Occluded,
        SceneCategory::Clutter,
        SceneCategory::Noisy,
    ];
}

/// The frames without the print.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum AbsentCategory {
    Black,
    White,
    Grey,
    Noise,
    Gradient,
    /// A photograph at an exposure of 0.2-2.
    Photo,
    PlainWall,
    /// A wall with photo posters of the print's size in perspective.
    PosterWall,
    /// The clutter world's look-alike print, where the print would be.
    Lookalike,
}

impl std::fmt::Display for AbsentCategory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self {
            AbsentCategory::Black => "black",
            AbsentCategory::White => "white",
            AbsentCategory::Grey => "grey",
            AbsentCategory::Noise => "noise",
            AbsentCategory::Gradient => "gradient",
            AbsentCategory::Photo => "photo",
            AbsentCategory::PlainWall => "plain_wall",
            AbsentCategory::PosterWall => "poster_wall",
            AbsentCategory::Lookalike => "lookalike",
        };
        f.write_str(name)
    }
}

impl AbsentCategory {
    pub const ALL: [AbsentCategory; 9] = [
        AbsentCategory::Black,
        AbsentCategory::White,
        AbsentCategory::Grey,
        AbsentCategory::Noise,
        AbsentCategory::Gradient,
        AbsentCategory::Photo,
        AbsentCategory::PlainWall,
        AbsentCategory::PosterWall,
        AbsentCategory::Lookalike,
    ];
}

/// One scene with the print.
#[derive(Debug, Clone)]
pub struct Scene {
    pub image: RgbImage,
    pub corners: Corners,
    /// Per corner: inside the image and not under the occluder.
    pub visible: [bool; 4],
    pub category: SceneCategory,
    pub seed: u64,
}

/// The homography that maps the source image's corners (0,0), (w,0), (w,h),
/// (0,h) onto `corners`.
fn source_to_frame(w: u32, h: u32, corners: &Corners) -> Option<Matrix3<f64>> {
    let (w, h) = (w as f64, h as f64);
    let from = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)].map(|(x, y)| Point2::new(x, y));
    crate::ibvs::depth::homography_from_points(&from, corners).ok()
}

/// Warps `src` onto `dst` so that its corners land on `corners` (TL, TR,
/// BR, BL), with `supersample`² samples per pixel: anti-aliased edges, and
/// a print minified by up to `supersample` x without aliasing. `alpha`
/// scales the coverage (1 = opaque).
pub fn warp_onto(dst: &mut RgbImage, src: &RgbImage, corners: &Corners, supersample: usize, alpha: f64) {
    let Some(h) = source_to_frame(src.width, src.height, corners) else {
        return;
    };
    let Some(inv) = h.try_inverse() else { return };
    let (xmin, xmax) = corners
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.x), b.max(p.x)));
    let (ymin, ymax) = corners
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.y), b.max(p.y)));
    let x0 = xmin.floor().max(0.0) as u32;
    let y0 = ymin.floor().max(0.0) as u32;
    let x1 = (xmax.ceil().max(0.0) as u32).min(dst.width);
    let y1 = (ymax.ceil().max(0.0) as u32).min(dst.height);
    let ss = supersample.max(1);
    let (sw, sh) = (src.width as f64, src.height as f64);
    for y in y0..y1 {
        for x in x0..x1 {
            let mut acc = [0.0f64; 3];
            let mut hits = 0usize;
            for sy in 0..ss {
                for sx in 0..ss {
                    // Pixel (x, y) covers [x - 0.5, x + 0.5]: the corners are
                    // in pixel-centre coordinates.
                    let px = x as f64 - 0.5 + (sx as f64 + 0.5) / ss as f64;
                    let py = y as f64 - 0.5 + (sy as f64 + 0.5) / ss as f64;
                    let p = inv * Vector3::new(px, py, 1.0);
                    if p.z.abs() < 1e-12 {
                        continue;
                    }
                    let (u, v) = (p.x / p.z, p.y / p.z);
                    if !(0.0..sw).contains(&u) || !(0.0..sh).contains(&v) {
                        continue;
                    }
                    let s = bilinear(src, u - 0.5, v - 0.5);
                    for c in 0..3 {
                        acc[c] += s[c];
                    }
                    hits += 1;
                }
            }
            if hits == 0 {
                continue;
            }
            let cover = alpha * hits as f64 / (ss * ss) as f64;
            let i = ((y * dst.width + x) * 3) as usize;
            for (d, a) in dst.data[i..i + 3].iter_mut().zip(acc) {
                let v = a / hits as f64;
                *d = (*d as f64 * (1.0 - cover) + v * cover).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

fn bilinear(src: &RgbImage, x: f64, y: f64) -> [f64; 3] {
    let x = x.clamp(0.0, (src.width - 1) as f64);
    let y = y.clamp(0.0, (src.height - 1) as f64);
    let (x0, y0) = (x as u32, y as u32);
    let (x1, y1) = ((x0 + 1).min(src.width - 1), (y0 + 1).min(src.height - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let at = |x: u32, y: u32, c: usize| src.data[((y * src.width + x) * 3) as usize + c] as f64;
    std::array::from_fn(|c| {
        let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
        let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
        top * (1.0 - fy) + bottom * fy
    })
}

/// A random crop of a photograph, scaled to the frame.
fn photo_background(photo: &RgbImage, width: u32, height: u32, rng: &mut ChaCha8Rng) -> RgbImage {
    let aspect = width as f64 / height as f64;
    let max_w = (photo.width as f64).min(photo.height as f64 * aspect);
    let cw = (max_w * rng.gen_range(0.35..1.0)).max(16.0);
    let ch = cw / aspect;
    let x = rng.gen_range(0.0..(photo.width as f64 - cw).max(1.0));
    let y = rng.gen_range(0.0..(photo.height as f64 - ch).max(1.0));
    let corners = [
        (0.0, 0.0),
        (width as f64, 0.0),
        (width as f64, height as f64),
        (0.0, height as f64),
    ]
    .map(|(u, v)| Point2::new(u - 0.5, v - 0.5));
    // Warp the crop's rectangle onto the frame: crop (x, y, cw, ch).
    let mut crop = RgbImage::new(cw as u32, ch as u32);
    for yy in 0..crop.height {
        let sy = (y as u32 + yy).min(photo.height - 1);
        for xx in 0..crop.width {
            let sx = (x as u32 + xx).min(photo.width - 1);
            let s = ((sy * photo.width + sx) * 3) as usize;
            let d = ((yy * crop.width + xx) * 3) as usize;
            crop.data[d..d + 3].copy_from_slice(&photo.data[s..s + 3]);
        }
    }
    let mut out = RgbImage::new(width, height);
    if crop.width >= width {
        out = resize_area(&crop, width, height);
    } else {
        warp_onto(&mut out, &crop, &corners, 1, 1.0);
    }
    if rng.gen_bool(0.5) {
        // Mirror: more variety from few photographs.
        let w = width as usize;
        for row in out.data.chunks_exact_mut(w * 3) {
            for x in 0..w / 2 {
                for c in 0..3 {
                    row.swap(x * 3 + c, (w - 1 - x) * 3 + c);
                }
            }
        }
    }
    out
}

/// A painted wall: a colour, a gentle lighting gradient, a little texture.
fn plain_wall(width: u32, height: u32, rng: &mut ChaCha8Rng, near: Option<[u8; 3]>) -> RgbImage {
    let base: [f64; 3] = match near {
        Some(c) => std::array::from_fn(|i| (c[i] as f64 + rng.gen_range(-18.0..18.0)).clamp(0.0, 255.0)),
        None => std::array::from_fn(|_| rng.gen_range(20.0..240.0)),
    };
    let (gx, gy) = (rng.gen_range(-0.25..0.25), rng.gen_range(-0.25..0.25));
    let mut out = RgbImage::new(width, height);
    for y in 0..height {
        for x in 0..width {
            let k = 1.0 + gx * (x as f64 / width as f64 - 0.5) + gy * (y as f64 / height as f64 - 0.5);
            let i = ((y * width + x) * 3) as usize;
            for (d, b) in out.data[i..i + 3].iter_mut().zip(base) {
                *d = (b * k).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    gaussian_noise(&mut out, rng.gen_range(0.5..3.0), rng);
    out
}

/// Colours of the print's border region (its outermost pixels), which the
/// plain wall copies sometimes: a wall the border does not contrast with.
fn border_colour(print: &RgbImage) -> [u8; 3] {
    let mut sum = [0u64; 3];
    let mut n = 0u64;
    for y in [2, print.height / 2, print.height - 3] {
        for x in [2, print.width / 2, print.width - 3] {
            if x != print.width / 2 || y != print.height / 2 {
                if let Some(p) = print.get(x, y) {
                    for c in 0..3 {
                        sum[c] += p[c] as u64;
                    }
                    n += 1;
                }
            }
        }
    }
    std::array::from_fn(|c| (sum[c] / n.max(1)) as u8)
}

/// Multiplies every channel by `gain` and adds `offset`, clipped.
fn expose(image: &mut RgbImage, gain: f64, offset: f64) {
    for v in image.data.iter_mut() {
        *v = (*v as f64 * gain + offset).round().clamp(0.0, 255.0) as u8;
    }
}

/// A radial light spot of `strength` grey levels at `centre`.
fn hotspot(image: &mut RgbImage, centre: Point2<f64>, radius: f64, strength: f64) {
    for y in 0..image.height {
        for x in 0..image.width {
            let d2 = (x as f64 - centre.x).powi(2) + (y as f64 - centre.y).powi(2);
            let add = strength * (-d2 / (2.0 * radius * radius)).exp();
            if add < 0.5 {
                continue;
            }
            let i = ((y * image.width + x) * 3) as usize;
            for c in 0..3 {
                image.data[i + c] = (image.data[i + c] as f64 + add).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// A filled random blob (a polygon around `centre` of radius about `r`).
fn blob(image: &mut RgbImage, centre: Point2<f64>, r: f64, colour: [u8; 3], rng: &mut ChaCha8Rng) {
    let n = rng.gen_range(5..10);
    let radii: Vec<f64> = (0..n).map(|_| r * rng.gen_range(0.7..1.3)).collect();
    let phase = rng.gen_range(0.0..std::f64::consts::TAU);
    let x0 = (centre.x - 1.4 * r).floor().max(0.0) as u32;
    let y0 = (centre.y - 1.4 * r).floor().max(0.0) as u32;
    let x1 = ((centre.x + 1.4 * r).ceil().max(0.0) as u32).min(image.width);
    let y1 = ((centre.y + 1.4 * r).ceil().max(0.0) as u32).min(image.height);
    for y in y0..y1 {
        for x in x0..x1 {
            let (dx, dy) = (x as f64 - centre.x, y as f64 - centre.y);
            let a = (dy.atan2(dx) - phase).rem_euclid(std::f64::consts::TAU);
            let k = a / std::f64::consts::TAU * n as f64;
            let (i, f) = (k.floor() as usize % n, k.fract());
            let rr = radii[i] * (1.0 - f) + radii[(i + 1) % n] * f;
            if dx * dx + dy * dy <= rr * rr {
                let o = ((y * image.width + x) * 3) as usize;
                image.data[o..o + 3].copy_from_slice(&colour);
            }
        }
    }
}

/// Whether `p` lies inside the convex quadrilateral `quad`.
fn inside_quad(quad: &Corners, p: Point2<f64>) -> bool {
    let sign = crate::ibvs::features::signed_area(quad).signum();
    (0..4).all(|i| {
        let (a, b) = (quad[i], quad[(i + 1) % 4]);
        ((b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)) * sign >= 0.0
    })
}

/// A camera pose over the flight envelope (0.5-3.2 m from the wall,
/// lateral +/-1.3 m, yaw +/-0.35 rad off the target, tilt +/-0.25 rad)
/// whose view shows all four corners at least 4 px inside the frame; the
/// corners.
fn random_view(camera: &PinholeCamera, rng: &mut ChaCha8Rng) -> Option<Corners> {
    let target = TargetGeometry::default();
    let centre = target.center.coords;
    for _ in 0..500 {
        let position = Vector3::new(
            centre.x + rng.gen_range(-1.3..=1.3),
            centre.y - rng.gen_range(0.5..=3.2),
            rng.gen_range(0.4..=1.9),
        );
        let to_target = centre - position;
        let yaw = to_target.y.atan2(to_target.x) + rng.gen_range(-0.35..=0.35);
        let w_t_c = camera_pose(position, rng.gen_range(-0.25..=0.25), rng.gen_range(-0.25..=0.25), yaw);
        let in_cam = target.corners_in_camera(&w_t_c);
        let mut corners = [Point2::origin(); 4];
        let mut ok = true;
        for (c, p) in corners.iter_mut().zip(in_cam.iter()) {
            match camera.project(p) {
                Some(px) if camera.contains(&px, 4.0) => *c = px,
                _ => ok = false,
            }
        }
        let span = (corners[1] - corners[0]).norm().min((corners[2] - corners[3]).norm());
        if ok && span >= 40.0 && crate::ibvs::features::is_convex(&corners) {
            return Some(corners);
        }
    }
    None
}

/// Camera-like artefacts every scene gets: a slight colour cast, a little
/// blur sometimes, noise, and the video stream's compression.
fn mild_artefacts(image: &mut RgbImage, rng: &mut ChaCha8Rng) -> Result<(), DatasetError> {
    let cast: [f64; 3] = std::array::from_fn(|_| rng.gen_range(0.93..1.07));
    for px in image.data.chunks_exact_mut(3) {
        for c in 0..3 {
            px[c] = (px[c] as f64 * cast[c]).round().clamp(0.0, 255.0) as u8;
        }
    }
    if rng.gen_bool(0.3) {
        box_blur(image, 1);
    }
    gaussian_noise(image, rng.gen_range(0.5..3.0), rng);
    jpeg_round_trip(image, rng.gen_range(75..=95))
}

/// Scene `index` of `category` for `seed`; deterministic.
pub fn scene(
    photos: &PhotoLibrary,
    print: &RgbImage,
    camera: &PinholeCamera,
    category: SceneCategory,
    seed: u64,
    index: u64,
) -> Result<Scene, DatasetError> {
    let s = sample_seed(seed ^ (category as u64 + 1).wrapping_mul(0x51_7cc1_b727_220a), index);
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let (w, h) = (camera.width, camera.height);
    let corners = random_view(camera, &mut rng)
        .ok_or_else(|| DatasetError::Config("no view of the target in 500 draws".into()))?;
    let photo_or_wall = |rng: &mut ChaCha8Rng| match photos.pick(rng) {
        Some(p) if rng.gen_bool(0.5) => photo_background(p, w, h, rng),
        _ => plain_wall(w, h, rng, None),
    };
    let mut image = match category {
        SceneCategory::PlainWall => {
            let near = rng.gen_bool(0.35).then(|| border_colour(print));
            plain_wall(w, h, &mut rng, near)
        }
        SceneCategory::PhotoWall | SceneCategory::Clutter => match photos.pick(&mut rng) {
            Some(p) => photo_background(p, w, h, &mut rng),
            None => return Err(DatasetError::Config("no photographs loaded".into())),
        },
        _ => photo_or_wall(&mut rng),
    };
    let mut visible = [true; 4];
    if category == SceneCategory::Clutter {
        // Patches of other photographs the print's size, around it.
        let across = (corners[1] - corners[0]).norm();
        for _ in 0..rng.gen_range(2..6) {
            let Some(p) = photos.pick(&mut rng) else { break };
            let patch = photo_background(p, 120, 80, &mut rng);
            for _try in 0..20 {
                let c = Point2::new(rng.gen_range(0.0..w as f64), rng.gen_range(0.0..h as f64));
                let half = across * rng.gen_range(0.35..0.6);
                let quad = [(-1.0, -0.67), (1.0, -0.67), (1.0, 0.67), (-1.0, 0.67)].map(|(x, y)| {
                    Point2::new(
                        c.x + x * half + rng.gen_range(-4.0..4.0),
                        c.y + y * half + rng.gen_range(-4.0..4.0),
                    )
                });
                let overlaps =
                    quad.iter().any(|q| inside_quad(&corners, *q)) || corners.iter().any(|q| inside_quad(&quad, *q));
                if !overlaps {
                    warp_onto(&mut image, &patch, &quad, 2, 1.0);
                    break;
                }
            }
        }
    }
    warp_onto(&mut image, print, &corners, 3, 1.0);
    let across = (corners[1] - corners[0]).norm();
    match category {
        SceneCategory::Bright => {
            expose(&mut image, rng.gen_range(1.2..1.9), rng.gen_range(0.0..40.0));
            let k = rng.gen_range(0..4);
            let centre =
                corners[k] + nalgebra::Vector2::new(rng.gen_range(-0.2..0.2), rng.gen_range(-0.2..0.2)) * across;
            hotspot(
                &mut image,
                centre,
                across * rng.gen_range(0.1..0.3),
                rng.gen_range(120.0..255.0),
            );
        }
        SceneCategory::Dark => {
            expose(&mut image, rng.gen_range(0.15..0.35), 0.0);
            gaussian_noise(&mut image, rng.gen_range(1.0..3.0), &mut rng);
        }
        SceneCategory::Occluded => {
            let k = rng.gen_range(0..4);
            let r = across * rng.gen_range(0.15..0.3);
            let centre = corners[k] + nalgebra::Vector2::new(rng.gen_range(-0.4..0.4), rng.gen_range(-0.4..0.4)) * r;
            if rng.gen_bool(0.5) {
                let colour = std::array::from_fn(|_| rng.gen_range(0..=255u8));
                blob(&mut image, centre, r, colour, &mut rng);
            } else if let Some(p) = photos.pick(&mut rng) {
                let patch = photo_background(p, 64, 64, &mut rng);
                let quad = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                    .map(|(x, y)| Point2::new(centre.x + x * r, centre.y + y * r));
                warp_onto(&mut image, &patch, &quad, 2, 1.0);
            }
            visible[k] = false;
        }
        SceneCategory::Noisy => {
            if rng.gen_bool(0.5) {
                box_blur(&mut image, rng.gen_range(1..=2));
            } else {
                motion_blur(
                    &mut image,
                    rng.gen_range(3..=7),
                    rng.gen_range(0.0..std::f64::consts::PI),
                );
            }
            gaussian_noise(&mut image, rng.gen_range(4.0..10.0), &mut rng);
            jpeg_round_trip(&mut image, rng.gen_range(25..=40))?;
        }
        _ => {}
    }
    if category != SceneCategory::Noisy {
        mild_artefacts(&mut image, &mut rng)?;
    }
    Ok(Scene {
        image,
        corners,
        visible,
        category,
        seed: s,
    })
}

/// Frame `index` of `category` without the print, for `seed`; deterministic.
pub fn absent_scene(
    photos: &PhotoLibrary,
    lookalike: &RgbImage,
    camera: &PinholeCamera,
    category: AbsentCategory,
    seed: u64,
    index: u64,
) -> Result<RgbImage, DatasetError> {
    let s = sample_seed(
        seed ^ (category as u64 + 101).wrapping_mul(0x2545_f491_4f6c_dd1d),
        index,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(s);
    let (w, h) = (camera.width, camera.height);
    let uniform = |level: [u8; 3]| {
        let mut img = RgbImage::new(w, h);
        for px in img.data.chunks_exact_mut(3) {
            px.copy_from_slice(&level);
        }
        img
    };
    let mut image = match category {
        AbsentCategory::Black => uniform([rng.gen_range(0..12); 3]),
        AbsentCategory::White => uniform([rng.gen_range(240..=255); 3]),
        AbsentCategory::Grey => {
            let v = rng.gen_range(20..235);
            if rng.gen_bool(0.5) {
                uniform([v; 3])
            } else {
                uniform(std::array::from_fn(|_| rng.gen_range(0..=255)))
            }
        }
        AbsentCategory::Noise => {
            let mut img = uniform([rng.gen_range(40..200); 3]);
            gaussian_noise(&mut img, rng.gen_range(10.0..80.0), &mut rng);
            if rng.gen_bool(0.5) {
                box_blur(&mut img, rng.gen_range(1..=3));
            }
            img
        }
        AbsentCategory::Gradient => {
            let a: [f64; 3] = std::array::from_fn(|_| rng.gen_range(0.0..255.0));
            let b: [f64; 3] = std::array::from_fn(|_| rng.gen_range(0.0..255.0));
            let angle = rng.gen_range(0.0..std::f64::consts::TAU);
            let radial = rng.gen_bool(0.3);
            let mut img = RgbImage::new(w, h);
            for y in 0..h {
                for x in 0..w {
                    let (u, v) = (x as f64 / w as f64 - 0.5, y as f64 / h as f64 - 0.5);
                    let t = if radial {
                        (u * u + v * v).sqrt() * 1.4
                    } else {
                        (u * angle.cos() + v * angle.sin() + 0.7) / 1.4
                    }
                    .clamp(0.0, 1.0);
                    let i = ((y * w + x) * 3) as usize;
                    for c in 0..3 {
                        img.data[i + c] = (a[c] * (1.0 - t) + b[c] * t).round() as u8;
                    }
                }
            }
            img
        }
        AbsentCategory::Photo => {
            let p = photos
                .pick(&mut rng)
                .ok_or_else(|| DatasetError::Config("no photographs loaded".into()))?;
            let mut img = photo_background(p, w, h, &mut rng);
            expose(&mut img, rng.gen_range(0.2..2.0), 0.0);
            img
        }
        AbsentCategory::PlainWall => plain_wall(w, h, &mut rng, None),
        AbsentCategory::PosterWall | AbsentCategory::Lookalike => {
            let mut img = match photos.pick(&mut rng) {
                Some(p) if rng.gen_bool(0.3) => photo_background(p, w, h, &mut rng),
                _ => plain_wall(w, h, &mut rng, None),
            };
            let corners =
                random_view(camera, &mut rng).ok_or_else(|| DatasetError::Config("no view in 500 draws".into()))?;
            if category == AbsentCategory::Lookalike {
                warp_onto(&mut img, lookalike, &corners, 3, 1.0);
            } else {
                let p = photos
                    .pick(&mut rng)
                    .ok_or_else(|| DatasetError::Config("no photographs loaded".into()))?;
                let poster = photo_background(p, 150, 100, &mut rng);
                warp_onto(&mut img, &poster, &corners, 3, 1.0);
                for _ in 0..rng.gen_range(0..3) {
                    if let Some(q) = random_view(camera, &mut rng) {
                        let p = photos
                            .pick(&mut rng)
                            .ok_or_else(|| DatasetError::Config("no photographs loaded".into()))?;
                        let poster = photo_background(p, 150, 100, &mut rng);
                        warp_onto(&mut img, &poster, &q, 2, 1.0);
                    }
                }
            }
            img
        }
    };
    mild_artefacts(&mut image, &mut rng)?;
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker(w: u32, h: u32, cell: u32) -> RgbImage {
        let mut img = RgbImage::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let v = if ((x / cell) + (y / cell)) % 2 == 0 { 230 } else { 20 };
                img.put(x, y, [v, v, v]);
            }
        }
        img
    }

    #[test]
    fn warping_onto_the_identity_rectangle_reproduces_the_source() {
        let src = checker(64, 48, 8);
        let mut dst = RgbImage::new(64, 48);
        let corners = [(0.0, 0.0), (64.0, 0.0), (64.0, 48.0), (0.0, 48.0)].map(|(x, y)| Point2::new(x - 0.5, y - 0.5));
        warp_onto(&mut dst, &src, &corners, 1, 1.0);
        let differing = src
            .data
            .iter()
            .zip(&dst.data)
            .filter(|(a, b)| (**a as i32 - **b as i32).abs() > 1)
            .count();
        assert_eq!(differing, 0);
    }

    #[test]
    fn warped_edges_are_anti_aliased() {
        // A white square on black, its left edge at x = 10.25 (pixel-centre
        // coordinates): the pixel it crosses is partly covered.
        let src = {
            let mut s = RgbImage::new(8, 8);
            s.data.fill(255);
            s
        };
        let mut dst = RgbImage::new(32, 32);
        let corners = [(10.25, 5.0), (20.0, 5.0), (20.0, 20.0), (10.25, 20.0)].map(|(x, y)| Point2::new(x, y));
        warp_onto(&mut dst, &src, &corners, 4, 1.0);
        let edge = dst.get(10, 12).unwrap()[0];
        assert!(edge > 60 && edge < 200, "edge pixel {edge}");
        assert_eq!(dst.get(12, 12).unwrap()[0], 255);
        assert_eq!(dst.get(8, 12).unwrap()[0], 0);
    }

    #[test]
    fn views_keep_the_target_inside_the_frame() {
        let cam = PinholeCamera::paper();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let c = random_view(&cam, &mut rng).unwrap();
            assert!(c.iter().all(|p| cam.contains(p, 4.0)));
            assert!(crate::ibvs::features::signed_area(&c) > 0.0, "clockwise in the image");
        }
    }

    #[test]
    fn scenes_are_deterministic_and_differ_by_index() {
        let photos = PhotoLibrary {
            split: PhotoSplit::Evaluation,
            photos: vec![checker(200, 150, 13)],
            paths: vec![],
        };
        let print = checker(60, 40, 10);
        let cam = PinholeCamera::paper();
        for category in SceneCategory::ALL {
            let a = scene(&photos, &print, &cam, category, 5, 1).unwrap();
            let b = scene(&photos, &print, &cam, category, 5, 1).unwrap();
            let c = scene(&photos, &print, &cam, category, 5, 2).unwrap();
            assert_eq!(a.image.data, b.image.data, "{category}");
            assert_eq!(a.corners, b.corners);
            assert_ne!(a.corners, c.corners);
        }
        for category in AbsentCategory::ALL {
            let a = absent_scene(&photos, &print, &cam, category, 5, 1).unwrap();
            let b = absent_scene(&photos, &print, &cam, category, 5, 1).unwrap();
            assert_eq!(a.data, b.data, "{category}");
        }
    }

    #[test]
    fn the_splits_share_no_package() {
        for p in PhotoSplit::Training.packages() {
            assert!(!PhotoSplit::Evaluation.packages().contains(p));
        }
        for reserved in ["mate-backgrounds", "ukui-wallpapers"] {
            assert!(!PhotoSplit::Training.packages().contains(&reserved));
        }
    }
}
