//! Texture sampling for the renderer: a [`Texture`] is an image with a
//! box-filtered mip pyramid, sampled nearest or bilinear, clamped or
//! repeated, from packed texels (the renderer's hot path).
//!
//! The images themselves are drawn in [`super::texgen`]. Textures are built
//! once and cached ([`Texture::cached`]): the generators are cheap but not
//! free, and worlds are built often (dataset generation builds one per
//! sample).

use std::sync::{Arc, OnceLock};

use crate::image::RgbImage;

// The generators and their constants used to live here; these keep the old
// `plant::texture::...` paths working.
pub use super::texgen::{
    generate_brick_texture, generate_floor_texture, generate_lookalike_texture, generate_marker_texture,
    generate_plain_wall_texture, generate_poster_texture, generate_target_texture, hash2, hash32, scale_rgb,
    target_texture, target_texture_ref, BRICK_TEXTURE_SIZE, BRICK_TILE_METRES, FLOOR_TEXTURE_SIZE, FLOOR_TILE_METRES,
    MARKER_CELLS, PLAIN_WALL_TEXTURE_SIZE, PLAIN_WALL_TILE_METRES, TARGET_TEXTURE_SIZE,
};

/// The most coordinates [`Texture::sample_bilinear_batch`] takes at once.
pub const SAMPLE_BATCH: usize = 64;

/// How texture coordinates outside [0, 1] are treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wrap {
    /// Clamp to the edge texel (prints, markers).
    Clamp,
    /// Repeat (tileable wall and floor textures).
    Repeat,
}

/// Texel filtering inside one mip level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Filter {
    Nearest,
    #[default]
    Bilinear,
}

/// One mip level with texels packed as 0x00BBGGRR, so a bilinear lookup
/// is four loads and a few integer multiplies (the renderer's hot path).
#[derive(Clone)]
struct Level {
    width: i32,
    height: i32,
    texels: Vec<u32>,
}

impl Level {
    fn from_image(img: &RgbImage) -> Self {
        let texels = img
            .data
            .chunks_exact(3)
            .map(|p| p[0] as u32 | (p[1] as u32) << 8 | (p[2] as u32) << 16)
            .collect();
        Self {
            width: img.width as i32,
            height: img.height as i32,
            texels,
        }
    }
}

/// A mip level with a border of one texel all round (the edge texel
/// repeated for a clamped texture, the opposite edge for a tiled one), so
/// that a bilinear lookup from coordinates in range needs no wrapping or
/// clamping of the second texel: rows of `width + 2` texels.
#[derive(Clone)]
struct PaddedLevel {
    width: f32,
    height: f32,
    /// Largest first texel index along x and y (width - 1, height - 1).
    x_max: i32,
    y_max: i32,
    stride: usize,
    texels: Vec<u32>,
}

impl PaddedLevel {
    fn new(level: &Level, wrap: Wrap) -> Self {
        let (w, h) = (level.width, level.height);
        let stride = w as usize + 2;
        let mut texels = Vec::with_capacity(stride * (h as usize + 2));
        let source = |i: i32, n: i32| match wrap {
            Wrap::Clamp => i.clamp(0, n - 1),
            Wrap::Repeat => i.rem_euclid(n),
        };
        for y in -1..=h {
            let row = source(y, h) as usize * w as usize;
            for x in -1..=w {
                texels.push(level.texels.get(row + source(x, w) as usize).copied().unwrap_or(0));
            }
        }
        Self {
            width: w as f32,
            height: h as f32,
            x_max: w - 1,
            y_max: h - 1,
            stride,
            texels,
        }
    }
}

/// Blends two packed texels with weight `f` in 0..=256 for `b`.
#[inline(always)]
fn lerp_packed(a: u32, b: u32, f: u32) -> u32 {
    let g = 256 - f;
    let rb = ((a & 0x00ff_00ff) * g + (b & 0x00ff_00ff) * f) >> 8;
    let gg = ((a & 0x0000_ff00) * g + (b & 0x0000_ff00) * f) >> 8;
    (rb & 0x00ff_00ff) | (gg & 0x0000_ff00)
}

#[inline(always)]
fn unpack(p: u32) -> [f32; 3] {
    [(p & 0xff) as f32, ((p >> 8) & 0xff) as f32, ((p >> 16) & 0xff) as f32]
}

/// A texture with a box-filtered mip pyramid. The pyramid matters: seen
/// from the start pose a target texel is ~10x smaller than a pixel, and
/// point-sampling it would alias into noise.
#[derive(Clone)]
pub struct Texture {
    base: RgbImage,
    levels: Vec<Level>,
    /// The same levels with a border, for [`Texture::sample_bilinear_packed`].
    padded: Vec<PaddedLevel>,
    wrap: Wrap,
}

impl std::fmt::Debug for Texture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Texture")
            .field("size", &(self.width(), self.height()))
            .field("levels", &self.levels.len())
            .field("wrap", &self.wrap)
            .finish()
    }
}

fn downsample(img: &RgbImage) -> RgbImage {
    let w = (img.width / 2).max(1);
    let h = (img.height / 2).max(1);
    let mut out = RgbImage::new(w, h);
    let sx = img.width.saturating_sub(1);
    let sy = img.height.saturating_sub(1);
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0u32; 3];
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let xx = (2 * x + dx).min(sx);
                let yy = (2 * y + dy).min(sy);
                let i = (yy as usize * img.width as usize + xx as usize) * 3;
                for (a, v) in acc.iter_mut().zip(&img.data[i..i + 3]) {
                    *a += *v as u32;
                }
            }
            out.put(
                x,
                y,
                [
                    ((acc[0] + 2) / 4) as u8,
                    ((acc[1] + 2) / 4) as u8,
                    ((acc[2] + 2) / 4) as u8,
                ],
            );
        }
    }
    out
}

impl Texture {
    /// Builds the pyramid down to a few texels. An empty or inconsistent
    /// image gives a single mid-grey texel (so sampling never indexes out of
    /// bounds).
    pub fn new(image: RgbImage, wrap: Wrap) -> Self {
        let base = if image.width == 0 || image.height == 0 || image.data.len() != image.step() * image.height as usize
        {
            let mut g = RgbImage::new(1, 1);
            g.put(0, 0, [128, 128, 128]);
            g
        } else {
            image
        };
        let mut levels = vec![Level::from_image(&base)];
        let mut current = base.clone();
        while current.width > 4 && current.height > 4 {
            current = downsample(&current);
            levels.push(Level::from_image(&current));
        }
        let padded = levels.iter().map(|l| PaddedLevel::new(l, wrap)).collect();
        Self {
            base,
            levels,
            padded,
            wrap,
        }
    }

    /// How coordinates outside [0, 1] are treated.
    pub fn wrap(&self) -> Wrap {
        self.wrap
    }

    /// Shares a texture built once per process.
    pub fn cached(cell: &'static OnceLock<Arc<Texture>>, make: impl FnOnce() -> Texture) -> Arc<Texture> {
        Arc::clone(cell.get_or_init(|| Arc::new(make())))
    }

    pub fn width(&self) -> u32 {
        self.base.width
    }

    pub fn height(&self) -> u32 {
        self.base.height
    }

    /// The full-resolution image.
    pub fn image(&self) -> &RgbImage {
        &self.base
    }

    /// Number of mip levels.
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Samples at texture coordinates (u right, v down, both in [0, 1] over
    /// the image) with `lod` = log2 of the pixel footprint in level-0
    /// texels (<= 0: full resolution). Returns RGB in 0..255.
    #[inline(always)]
    pub fn sample(&self, u: f32, v: f32, lod: f32, filter: Filter) -> [f32; 3] {
        let li = if lod > 0.5 {
            ((lod + 0.5) as usize).min(self.levels.len() - 1)
        } else {
            0
        };
        let lv = &self.levels[li];
        let (w, h) = (lv.width, lv.height);
        let x = u * w as f32 - 0.5;
        let y = v * h as f32 - 0.5;
        let t = &lv.texels;
        let get = |i: usize| t.get(i).copied().unwrap_or(0);
        match filter {
            Filter::Nearest => {
                let (xi, _) = self.wrap_pair(fast_floor(x + 0.5), w);
                let (yi, _) = self.wrap_pair(fast_floor(y + 0.5), h);
                unpack(get(yi * w as usize + xi))
            }
            Filter::Bilinear => {
                let x0 = fast_floor(x);
                let y0 = fast_floor(y);
                let fx = ((x - x0 as f32) * 256.0) as u32;
                let fy = ((y - y0 as f32) * 256.0) as u32;
                let (xa, xb) = self.wrap_pair(x0, w);
                let (ya, yb) = self.wrap_pair(y0, h);
                let (ra, rb) = (ya * w as usize, yb * w as usize);
                let top = lerp_packed(get(ra + xa), get(ra + xb), fx.min(256));
                let bot = lerp_packed(get(rb + xa), get(rb + xb), fx.min(256));
                unpack(lerp_packed(top, bot, fy.min(256)))
            }
        }
    }

    /// [`Texture::sample`] with [`Filter::Bilinear`] (the same texels and
    /// weights, so the same result), as a packed texel 0x00BBGGRR, for
    /// coordinates that a tiled texture has wrapped into [0, 1) (a clamped
    /// one takes any): the padded levels need no wrapping, which makes it
    /// the renderer's fast path.
    #[inline(always)]
    pub fn sample_bilinear_packed(&self, u: f32, v: f32, lod: f32) -> u32 {
        let li = if lod > 0.5 {
            ((lod + 0.5) as usize).min(self.padded.len().saturating_sub(1))
        } else {
            0
        };
        let Some(lv) = self.padded.get(li) else {
            return 0;
        };
        let x = u * lv.width - 0.5;
        let y = v * lv.height - 0.5;
        let x0 = fast_floor(x);
        let y0 = fast_floor(y);
        let fx = (((x - x0 as f32) * 256.0) as u32).min(256);
        let fy = (((y - y0 as f32) * 256.0) as u32).min(256);
        let i = (y0.clamp(-1, lv.y_max) + 1) as usize * lv.stride + (x0.clamp(-1, lv.x_max) + 1) as usize;
        let t = &lv.texels;
        let (Some(top), Some(bottom)) = (t.get(i..i + 2), t.get(i + lv.stride..i + lv.stride + 2)) else {
            return 0;
        };
        let a = lerp_packed(top[0], top[1], fx);
        let b = lerp_packed(bottom[0], bottom[1], fx);
        lerp_packed(a, b, fy)
    }

    /// [`Texture::sample_bilinear_packed`] over a batch of up to
    /// [`SAMPLE_BATCH`] coordinates, unpacked: `out[c][i]` is channel c
    /// (R, G, B) of the sample at `u[i]`, `v[i]`, `lod[i]`. Each run of
    /// samples from one mip level (a batch on a surface is mostly one run:
    /// the level changes slowly) goes through separate loops over arrays
    /// for the addresses, the loads and the blends, so that all but the
    /// loads vectorize; the values are the same.
    #[inline(always)]
    pub fn sample_bilinear_batch<F: Floor>(&self, u: &[f32], v: &[f32], lod: &[f32], out: [&mut [f32]; 3]) {
        let [out_r, out_g, out_b] = out;
        let n = u
            .len()
            .min(v.len())
            .min(lod.len())
            .min(out_r.len())
            .min(out_g.len())
            .min(out_b.len())
            .min(SAMPLE_BATCH);
        let top = self.padded.len().saturating_sub(1) as f32;
        let mut level = [0.0f32; SAMPLE_BATCH];
        let level = &mut level[..n];
        for (l, &d) in level.iter_mut().zip(&lod[..n]) {
            // (d + 0.5) as usize for d > 0.5, capped, in float arithmetic
            // (integer min/max and saturating conversions do not vectorize
            // on the baseline target).
            let whole = F::floor(d + 0.5).min(top);
            *l = if d > 0.5 { whole } else { 0.0 };
        }
        let mut start = 0;
        while start < n {
            let l = level[start];
            let end = level[start..].iter().position(|&x| x != l).map_or(n, |k| start + k);
            let run = start..end;
            match self.padded.get(int_of(l).max(0) as usize) {
                Some(lv) if lv.texels.len() < (1 << 22) => sample_run::<F>(
                    lv,
                    &u[run.clone()],
                    &v[run.clone()],
                    [&mut out_r[run.clone()], &mut out_g[run.clone()], &mut out_b[run]],
                ),
                _ => {
                    for i in run {
                        let [r, g, b] = unpack(self.sample_bilinear_packed(u[i], v[i], lod[i]));
                        (out_r[i], out_g[i], out_b[i]) = (r, g, b);
                    }
                }
            }
            start = end;
        }
    }

    /// Texel indices (i, i + 1) along an axis of `n` texels, wrapped or
    /// clamped. The common in-range case avoids an integer division.
    #[inline]
    fn wrap_pair(&self, i: i32, n: i32) -> (usize, usize) {
        match self.wrap {
            Wrap::Clamp => (i.clamp(0, n - 1) as usize, (i + 1).clamp(0, n - 1) as usize),
            Wrap::Repeat => {
                let a = if i >= 0 && i < n { i } else { i.rem_euclid(n) };
                let b = if a + 1 >= n { 0 } else { a + 1 };
                (a as usize, b as usize)
            }
        }
    }
}

/// Bilinear samples of one padded level with fewer than 2^22 texels (so
/// that every index is an exact f32): `sample_bilinear_packed`'s texels and
/// weights, computed in float arithmetic that vectorizes.
#[inline(always)]
fn sample_run<F: Floor>(lv: &PaddedLevel, u: &[f32], v: &[f32], out: [&mut [f32]; 3]) {
    let [out_r, out_g, out_b] = out;
    let n = u
        .len()
        .min(v.len())
        .min(out_r.len())
        .min(out_g.len())
        .min(out_b.len())
        .min(SAMPLE_BATCH);
    let (u, v) = (&u[..n], &v[..n]);
    let mut index = [0u32; SAMPLE_BATCH];
    let mut wx = [0u32; SAMPLE_BATCH];
    let mut wy = [0u32; SAMPLE_BATCH];
    let (index, wx, wy) = (&mut index[..n], &mut wx[..n], &mut wy[..n]);
    let stride = lv.stride as f32;
    let (x_max, y_max) = (lv.x_max as f32, lv.y_max as f32);
    for i in 0..n {
        let x = u[i] * lv.width - 0.5;
        let y = v[i] * lv.height - 0.5;
        let x0 = F::floor(x);
        let y0 = F::floor(y);
        wx[i] = int_of(F::floor((x - x0) * 256.0).clamp(0.0, 256.0)) as u32;
        wy[i] = int_of(F::floor((y - y0) * 256.0).clamp(0.0, 256.0)) as u32;
        let xi = x0.max(-1.0).min(x_max) + 1.0;
        let yi = y0.max(-1.0).min(y_max) + 1.0;
        index[i] = int_of(yi * stride + xi) as u32;
    }
    let mut t00 = [0u32; SAMPLE_BATCH];
    let mut t01 = [0u32; SAMPLE_BATCH];
    let mut t10 = [0u32; SAMPLE_BATCH];
    let mut t11 = [0u32; SAMPLE_BATCH];
    let (t00, t01, t10, t11) = (&mut t00[..n], &mut t01[..n], &mut t10[..n], &mut t11[..n]);
    let t = &lv.texels;
    let s = lv.stride;
    for i in 0..n {
        let k = index[i] as usize;
        if let (Some(top), Some(bottom)) = (t.get(k..k + 2), t.get(k + s..k + s + 2)) {
            t00[i] = top[0];
            t01[i] = top[1];
            t10[i] = bottom[0];
            t11[i] = bottom[1];
        }
    }
    for i in 0..n {
        let top = lerp_packed(t00[i], t01[i], wx[i]);
        let bottom = lerp_packed(t10[i], t11[i], wx[i]);
        let p = lerp_packed(top, bottom, wy[i]);
        out_r[i] = (p & 0xff) as i32 as f32;
        out_g[i] = ((p >> 8) & 0xff) as i32 as f32;
        out_b[i] = ((p >> 16) & 0xff) as i32 as f32;
    }
}

/// floor() for values well inside the i32 range, without a libm call (the
/// baseline x86-64 target has no SSE4.1 rounding instruction). Saturates
/// for huge or NaN inputs, which the samplers then clamp or wrap.
#[inline]
pub fn fast_floor(x: f32) -> i32 {
    let t = x as i32;
    if (t as f32) > x {
        t - 1
    } else {
        t
    }
}

/// 1.5 * 2^23: adding it to an f32 of magnitude below 2^22 rounds it to
/// an integer (to nearest), which then sits in the low mantissa bits.
const ROUNDING: f32 = 12_582_912.0;

/// floor(x) for |x| < 2^22 (clamped to +-4e6 first, NaN to -4e6) in plain
/// float arithmetic, so that a loop of it vectorizes (a saturating `as`
/// conversion does not, cheaply, on the baseline x86-64 target).
#[inline(always)]
#[allow(clippy::manual_clamp)] // max/min turn NaN into -4e6; clamp keeps NaN
pub fn floor_small(x: f32) -> f32 {
    let x = x.max(-4e6).min(4e6);
    let r = (x + ROUNDING) - ROUNDING;
    if r > x {
        r - 1.0
    } else {
        r
    }
}

/// A floor for vectorized loops: floor(x) of x clamped to +-4e6 (NaN to
/// -4e6), computed the way the instruction set at hand does it fastest, the
/// same value either way.
pub trait Floor: Copy {
    fn floor(x: f32) -> f32;
}

/// [`floor_small`]: plain float arithmetic (SSE2 has no rounding
/// instruction; `f32::floor` would call libm per element).
#[derive(Debug, Clone, Copy)]
pub struct PortableFloor;

impl Floor for PortableFloor {
    #[inline(always)]
    fn floor(x: f32) -> f32 {
        floor_small(x)
    }
}

/// `f32::floor` on the clamped value: one rounding instruction where the
/// code is compiled with SSE4.1 (AVX2 implies it).
#[derive(Debug, Clone, Copy)]
pub struct NativeFloor;

impl Floor for NativeFloor {
    #[inline(always)]
    #[allow(clippy::manual_clamp)] // max/min turn NaN into -4e6; clamp keeps NaN
    fn floor(x: f32) -> f32 {
        x.max(-4e6).min(4e6).floor()
    }
}

/// The integer an integral `x` with |x| < 2^22 holds (what
/// [`floor_small`] returns), by the same rounding bias.
#[inline(always)]
pub fn int_of(x: f32) -> i32 {
    (x + ROUNDING).to_bits() as i32 - ROUNDING.to_bits() as i32
}

/// A cheap log2 (piecewise-linear in the mantissa, error < 0.09): enough to
/// pick a mip level. Returns a large negative number for x <= 0.
#[inline(always)]
pub fn fast_log2(x: f32) -> f32 {
    if x.is_nan() || x <= 0.0 {
        return -128.0;
    }
    let bits = x.to_bits();
    let exponent = ((bits >> 23) & 0xff) as i32 - 127;
    let mantissa = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    exponent as f32 + (mantissa - 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampler_interpolates_and_clamps() {
        let mut img = RgbImage::new(2, 1);
        img.put(0, 0, [0, 0, 0]);
        img.put(1, 0, [200, 100, 50]);
        let t = Texture::new(img, Wrap::Clamp);
        let mid = t.sample(0.5, 0.5, 0.0, Filter::Bilinear);
        assert!((mid[0] - 100.0).abs() < 1.01);
        let left = t.sample(-3.0, 0.5, 0.0, Filter::Bilinear);
        assert_eq!(left, [0.0, 0.0, 0.0]);
        for x in [0.001f32, 0.7, 1.0, 3.3, 1024.0, 1e6] {
            assert!((fast_log2(x) - x.log2()).abs() < 0.09, "{x}");
        }
        for x in [-2.5f32, -1.0, -0.2, 0.0, 0.3, 7.9] {
            assert_eq!(fast_floor(x), x.floor() as i32);
        }
        for x in [
            -4096.5f32,
            -2.5,
            -1.0,
            -0.2,
            -0.0,
            0.0,
            0.3,
            0.5,
            1.0,
            1.5,
            2.5,
            3.0,
            7.9,
            255.99,
            1e6 + 0.5,
        ] {
            assert_eq!(floor_small(x), x.floor(), "{x}");
            assert_eq!(int_of(floor_small(x)), x.floor() as i32, "{x}");
        }
        for x in [
            -4096.5f32,
            -2.5,
            -0.2,
            0.0,
            0.5,
            3.0,
            1e6 + 0.5,
            5e6,
            -1e9,
            f32::NAN,
            f32::INFINITY,
        ] {
            assert_eq!(
                NativeFloor::floor(x).to_bits(),
                PortableFloor::floor(x).to_bits(),
                "{x}"
            );
        }
        assert_eq!(floor_small(f32::NAN), -4e6);
        assert_eq!(floor_small(f32::INFINITY), 4e6);
        let empty = Texture::new(RgbImage::new(0, 0), Wrap::Repeat);
        assert_eq!(empty.sample(0.3, 0.3, 4.0, Filter::Bilinear), [128.0, 128.0, 128.0]);
        assert_eq!(
            unpack(empty.sample_bilinear_packed(0.3, 0.3, 4.0)),
            [128.0, 128.0, 128.0]
        );
    }

    #[test]
    fn the_padded_sampler_matches_the_general_one() {
        for (img, wrap) in [
            (super::super::texgen::generate_marker_texture(7), Wrap::Clamp),
            (super::super::texgen::generate_floor_texture(), Wrap::Repeat),
            (target_texture(), Wrap::Clamp),
        ] {
            let t = Texture::new(img, wrap);
            let mut state = 12345u32;
            let mut next = || {
                state = hash32(state);
                state as f32 / u32::MAX as f32
            };
            for _ in 0..20_000 {
                let (mut u, mut v) = (next() * 1.4 - 0.2, next() * 1.4 - 0.2);
                if wrap == Wrap::Repeat {
                    u = u - u.floor();
                    v = v - v.floor();
                }
                let lod = next() * 12.0 - 2.0;
                let a = t.sample(u, v, lod, Filter::Bilinear);
                let b = unpack(t.sample_bilinear_packed(u, v, lod));
                assert_eq!(a, b, "u {u} v {v} lod {lod}");
            }
            // Batches: one level throughout, and mixed levels.
            for lod_spread in [0.0f32, 3.0] {
                let mut us = [0.0f32; SAMPLE_BATCH];
                let mut vs = [0.0f32; SAMPLE_BATCH];
                let mut lods = [0.0f32; SAMPLE_BATCH];
                let base = next() * 6.0;
                for i in 0..SAMPLE_BATCH {
                    us[i] = next();
                    vs[i] = next();
                    lods[i] = base + next() * lod_spread;
                }
                for n in [1, 7, SAMPLE_BATCH] {
                    let mut r = [0.0f32; SAMPLE_BATCH];
                    let mut g = [0.0f32; SAMPLE_BATCH];
                    let mut b = [0.0f32; SAMPLE_BATCH];
                    t.sample_bilinear_batch::<PortableFloor>(&us[..n], &vs[..n], &lods[..n], [&mut r, &mut g, &mut b]);
                    let mut r2 = [0.0f32; SAMPLE_BATCH];
                    let mut g2 = [0.0f32; SAMPLE_BATCH];
                    let mut b2 = [0.0f32; SAMPLE_BATCH];
                    t.sample_bilinear_batch::<NativeFloor>(&us[..n], &vs[..n], &lods[..n], [&mut r2, &mut g2, &mut b2]);
                    assert_eq!((r, g, b), (r2, g2, b2));
                    for i in 0..n {
                        let want = unpack(t.sample_bilinear_packed(us[i], vs[i], lods[i]));
                        assert_eq!([r[i], g[i], b[i]], want, "lod {}", lods[i]);
                    }
                }
            }
        }
    }
}
