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
    pub wrap: Wrap,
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
        Self { base, levels, wrap }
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

/// A cheap log2 (piecewise-linear in the mantissa, error < 0.09): enough to
/// pick a mip level. Returns a large negative number for x <= 0.
#[inline]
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
        let empty = Texture::new(RgbImage::new(0, 0), Wrap::Repeat);
        assert_eq!(empty.sample(0.3, 0.3, 4.0, Filter::Bilinear), [128.0, 128.0, 128.0]);
    }
}
