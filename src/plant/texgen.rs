//! Procedural, deterministic texture generation for the simulated worlds:
//! the target print, its look-alike, posters, markers, brick, plain wall
//! and floor, drawn on a small `Canvas` with hash and value noise.
//!
//! Everything is drawn in code (no files, no downloads) so that every build
//! renders the same pixels. [`super::world`] turns the images into sampled
//! [`super::texture::Texture`]s, built once and cached.

use std::sync::OnceLock;

use crate::image::RgbImage;

/// Target texture size in pixels (3:2 like the 0.30 m x 0.20 m print).
pub const TARGET_TEXTURE_SIZE: (u32, u32) = (600, 400);

/// Side of the square tileable brick texture, pixels; it covers
/// [`BRICK_TILE_METRES`].
pub const BRICK_TEXTURE_SIZE: u32 = 512;
/// Physical side of one brick tile: 5 bricks of 0.21 m pitch across and 14
/// courses of 0.075 m up, so the tile repeats without a seam.
pub const BRICK_TILE_METRES: f64 = 1.05;
/// Side of the plain wall texture in pixels, and its physical size.
pub const PLAIN_WALL_TEXTURE_SIZE: u32 = 256;
pub const PLAIN_WALL_TILE_METRES: f64 = 1.024;
/// Floor texture side in pixels and physical size (two 0.5 m tiles across).
pub const FLOOR_TEXTURE_SIZE: u32 = 256;
pub const FLOOR_TILE_METRES: f64 = 1.0;

// ---------------------------------------------------------------- hashing

/// A 32-bit integer hash (lowbias32): fast, deterministic, well mixed.
pub fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// Hash of a 2-D integer lattice point and a seed, in [0, 1).
pub fn hash2(x: i32, y: i32, seed: u32) -> f32 {
    let h = hash32((x as u32).wrapping_mul(0x9e37_79b9) ^ hash32((y as u32) ^ seed.wrapping_mul(0x85eb_ca6b)));
    (h >> 8) as f32 / (1u32 << 24) as f32
}

/// Smooth value noise in [0, 1) on a lattice of `cell` pixels, periodic
/// with `period` cells so that tiles repeat without a seam.
fn value_noise(x: f32, y: f32, cell: f32, period: i32, seed: u32) -> f32 {
    let fx = x / cell;
    let fy = y / cell;
    let x0 = fx.floor();
    let y0 = fy.floor();
    let tx = fx - x0;
    let ty = fy - y0;
    let sx = tx * tx * (3.0 - 2.0 * tx);
    let sy = ty * ty * (3.0 - 2.0 * ty);
    let w = |i: i32| i.rem_euclid(period.max(1));
    let (xi, yi) = (x0 as i32, y0 as i32);
    let a = hash2(w(xi), w(yi), seed);
    let b = hash2(w(xi + 1), w(yi), seed);
    let c = hash2(w(xi), w(yi + 1), seed);
    let d = hash2(w(xi + 1), w(yi + 1), seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

// ---------------------------------------------------------------- canvas

/// A minimal drawing surface over [`RgbImage`] for the generators.
struct Canvas {
    img: RgbImage,
}

fn clamp_u8(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

fn shade(rgb: [u8; 3], k: f32) -> [u8; 3] {
    [
        clamp_u8(rgb[0] as f32 * k),
        clamp_u8(rgb[1] as f32 * k),
        clamp_u8(rgb[2] as f32 * k),
    ]
}

impl Canvas {
    fn new(w: u32, h: u32, fill: [u8; 3]) -> Self {
        let mut img = RgbImage::new(w, h);
        for px in img.data.chunks_exact_mut(3) {
            px.copy_from_slice(&fill);
        }
        Self { img }
    }

    fn w(&self) -> i32 {
        self.img.width as i32
    }

    fn h(&self) -> i32 {
        self.img.height as i32
    }

    fn put(&mut self, x: i32, y: i32, rgb: [u8; 3]) {
        if x >= 0 && y >= 0 {
            self.img.put(x as u32, y as u32, rgb);
        }
    }

    /// Fills the half-open rectangle [x0, x1) x [y0, y1).
    fn rect(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, rgb: [u8; 3]) {
        for y in y0.max(0)..y1.min(self.h()) {
            for x in x0.max(0)..x1.min(self.w()) {
                self.put(x, y, rgb);
            }
        }
    }

    /// A rectangle outline of thickness `t` inside [x0, x1) x [y0, y1).
    fn frame(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, t: i32, rgb: [u8; 3]) {
        self.rect(x0, y0, x1, y0 + t, rgb);
        self.rect(x0, y1 - t, x1, y1, rgb);
        self.rect(x0, y0, x0 + t, y1, rgb);
        self.rect(x1 - t, y0, x1, y1, rgb);
    }

    /// A filled ellipse with semi-axes (a, b), rotated by `angle` rad.
    fn ellipse(&mut self, cx: f32, cy: f32, a: f32, b: f32, angle: f32, rgb: [u8; 3]) {
        let r = a.max(b).ceil() as i32 + 1;
        let (s, c) = angle.sin_cos();
        for y in (cy as i32 - r)..=(cy as i32 + r) {
            for x in (cx as i32 - r)..=(cx as i32 + r) {
                let dx = x as f32 + 0.5 - cx;
                let dy = y as f32 + 0.5 - cy;
                let u = c * dx + s * dy;
                let v = -s * dx + c * dy;
                if (u / a).powi(2) + (v / b).powi(2) <= 1.0 {
                    self.put(x, y, rgb);
                }
            }
        }
    }

    fn circle(&mut self, cx: f32, cy: f32, r: f32, rgb: [u8; 3]) {
        self.ellipse(cx, cy, r, r, 0.0, rgb);
    }

    /// A ring between radii r0 < r1.
    fn ring(&mut self, cx: f32, cy: f32, r0: f32, r1: f32, rgb: [u8; 3]) {
        let r = r1.ceil() as i32 + 1;
        for y in (cy as i32 - r)..=(cy as i32 + r) {
            for x in (cx as i32 - r)..=(cx as i32 + r) {
                let d = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)).sqrt();
                if d >= r0 && d <= r1 {
                    self.put(x, y, rgb);
                }
            }
        }
    }

    /// A thick line segment.
    fn line(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, width: f32, rgb: [u8; 3]) {
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len2 = (dx * dx + dy * dy).max(1e-6);
        let pad = width.ceil() as i32 + 1;
        for y in (y0.min(y1) as i32 - pad)..=(y0.max(y1) as i32 + pad) {
            for x in (x0.min(x1) as i32 - pad)..=(x0.max(x1) as i32 + pad) {
                let px = x as f32 + 0.5 - x0;
                let py = y as f32 + 0.5 - y0;
                let t = ((px * dx + py * dy) / len2).clamp(0.0, 1.0);
                let d2 = (px - t * dx).powi(2) + (py - t * dy).powi(2);
                if d2 <= (width * 0.5).powi(2) {
                    self.put(x, y, rgb);
                }
            }
        }
    }

    /// A filled triangle.
    fn triangle(&mut self, p: [(f32, f32); 3], rgb: [u8; 3]) {
        let xmin = p.iter().map(|q| q.0).fold(f32::MAX, f32::min) as i32;
        let xmax = p.iter().map(|q| q.0).fold(f32::MIN, f32::max) as i32 + 1;
        let ymin = p.iter().map(|q| q.1).fold(f32::MAX, f32::min) as i32;
        let ymax = p.iter().map(|q| q.1).fold(f32::MIN, f32::max) as i32 + 1;
        let edge = |a: (f32, f32), b: (f32, f32), x: f32, y: f32| (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0);
        for y in ymin..=ymax {
            for x in xmin..=xmax {
                let (fx, fy) = (x as f32 + 0.5, y as f32 + 0.5);
                let e0 = edge(p[0], p[1], fx, fy);
                let e1 = edge(p[1], p[2], fx, fy);
                let e2 = edge(p[2], p[0], fx, fy);
                if (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0) {
                    self.put(x, y, rgb);
                }
            }
        }
    }

    /// "Text": a row of word-like blocks of height `h`, from x0 to at most x1.
    fn text_line(&mut self, x0: i32, y: i32, x1: i32, h: i32, seed: u32, rgb: [u8; 3]) {
        let mut x = x0;
        let mut i = 0;
        while x < x1 {
            let word = 3 * h + (hash2(i, 7, seed) * 5.0 * h as f32) as i32;
            let end = (x + word).min(x1);
            self.rect(x, y, end, y + h, rgb);
            x = end + h + h / 2;
            i += 1;
        }
    }

    /// Multiplies every pixel by a paper-grain noise factor in [1-a, 1+a].
    fn grain(&mut self, amplitude: f32, seed: u32) {
        let w = self.w();
        let h = self.h();
        for y in 0..h {
            for x in 0..w {
                let n = value_noise(x as f32, y as f32, 3.0, i32::MAX, seed) - 0.5;
                let i = ((y * w + x) * 3) as usize;
                let k = 1.0 + 2.0 * amplitude * n;
                for c in 0..3 {
                    self.img.data[i + c] = clamp_u8(self.img.data[i + c] as f32 * k);
                }
            }
        }
    }
}

// ---------------------------------------------------------------- palette

const TEA_YELLOW: [u8; 3] = [242, 192, 46];
const TEA_GREEN: [u8; 3] = [22, 84, 46];
const TEA_RED: [u8; 3] = [190, 30, 38];
const TEA_NAVY: [u8; 3] = [22, 28, 74];
const PAPER_WHITE: [u8; 3] = [250, 248, 240];
const INK: [u8; 3] = [40, 34, 30];

/// Draws the tea leaf emblem: a white disc with a green ring and two leaves.
fn leaf_emblem(c: &mut Canvas, cx: f32, cy: f32, r: f32) {
    c.circle(cx, cy, r, PAPER_WHITE);
    c.ring(cx, cy, r * 0.86, r * 0.95, TEA_GREEN);
    c.ellipse(cx - r * 0.22, cy + r * 0.05, r * 0.48, r * 0.2, -0.8, [46, 140, 60]);
    c.ellipse(cx + r * 0.25, cy - r * 0.05, r * 0.42, r * 0.17, 0.6, [30, 110, 50]);
    c.line(
        cx - r * 0.55,
        cy + r * 0.45,
        cx + r * 0.1,
        cy - r * 0.1,
        r * 0.05,
        TEA_GREEN,
    );
}

/// The teabag-like target print, 600 x 400 px, its top-left at pixel (0, 0).
///
/// A yellow tea-package label inside a dark green border, with a red brand
/// band of white letter blocks, a leaf emblem at the lower right, lines of
/// "text" at the lower left and, at its own top-left only, a dark navy
/// block holding a white tea-bag tag on a string. That corner block makes
/// every rotation and flip of the print distinguishable, which the CNN
/// needs to output the corners in the target's own order.
pub fn generate_target_texture() -> RgbImage {
    let (w, h) = (TARGET_TEXTURE_SIZE.0 as i32, TARGET_TEXTURE_SIZE.1 as i32);
    let mut c = Canvas::new(w as u32, h as u32, TEA_YELLOW);
    // Border and a thin inner rule.
    c.frame(0, 0, w, h, 18, TEA_GREEN);
    c.frame(26, 26, w - 26, h - 26, 4, PAPER_WHITE);
    // The asymmetric top-left block: navy square touching the border.
    c.rect(18, 18, 150, 150, TEA_NAVY);
    // The tea-bag string from the block into the label, and its tag.
    c.line(128.0, 128.0, 205.0, 228.0, 4.0, PAPER_WHITE);
    c.rect(40, 44, 112, 96, PAPER_WHITE);
    c.rect(46, 50, 106, 90, TEA_RED);
    c.circle(76.0, 70.0, 10.0, PAPER_WHITE);
    c.line(112.0, 70.0, 128.0, 128.0, 4.0, PAPER_WHITE);
    // Brand band: red band with white letter-like blocks.
    c.rect(170, 52, w - 40, 132, TEA_RED);
    let letters = [26, 14, 30, 22, 14, 34, 20, 26, 14];
    let mut x = 188;
    for (i, lw) in letters.iter().enumerate() {
        let top = if i % 3 == 1 { 66 } else { 72 };
        c.rect(x, top, x + lw, 118, PAPER_WHITE);
        if i % 4 == 2 {
            c.rect(x + lw / 3, 86, x + 2 * lw / 3, 104, TEA_RED);
        }
        x += lw + 14;
    }
    // Sub-brand strip of small navy blocks under the band.
    c.text_line(172, 146, w - 60, 12, 11, TEA_NAVY);
    // Emblem at the lower right.
    leaf_emblem(&mut c, 462.0, 272.0, 78.0);
    // Text lines at the lower left, plus a green tag shape.
    c.text_line(48, 256, 330, 14, 3, INK);
    c.text_line(48, 284, 300, 14, 5, INK);
    c.text_line(48, 312, 250, 14, 9, INK);
    c.rect(48, 338, 190, 360, TEA_GREEN);
    c.triangle([(190.0, 338.0), (206.0, 349.0), (190.0, 360.0)], TEA_GREEN);
    c.grain(0.04, 17);
    c.img
}

/// A look-alike of the target for the clutter world: the same palette and
/// parts, laid out differently (vertical band, block at the top-right,
/// emblem in the middle), so colour alone cannot tell it from the target.
pub fn generate_lookalike_texture() -> RgbImage {
    let (w, h) = (TARGET_TEXTURE_SIZE.0 as i32, TARGET_TEXTURE_SIZE.1 as i32);
    let mut c = Canvas::new(w as u32, h as u32, TEA_YELLOW);
    c.frame(0, 0, w, h, 18, TEA_GREEN);
    c.rect(40, 40, 150, h - 40, TEA_RED);
    let mut y = 60;
    for (i, lh) in [24, 14, 30, 18, 26, 14, 22].iter().enumerate() {
        let left = if i % 2 == 0 { 62 } else { 70 };
        c.rect(left, y, 128, y + lh, PAPER_WHITE);
        y += lh + 14;
    }
    c.rect(w - 140, 18, w - 18, 130, TEA_NAVY);
    c.circle((w - 79) as f32, 74.0, 24.0, PAPER_WHITE);
    leaf_emblem(&mut c, 330.0, 210.0, 92.0);
    c.text_line(190, 330, w - 50, 14, 21, INK);
    c.text_line(190, 356, w - 120, 14, 23, INK);
    c.grain(0.04, 29);
    c.img
}

/// Other printed posters / packs of the target's size for the clutter
/// world; `index` picks one of five designs (it wraps around).
pub fn generate_poster_texture(index: u32) -> RgbImage {
    let (w, h) = (TARGET_TEXTURE_SIZE.0 as i32, TARGET_TEXTURE_SIZE.1 as i32);
    let (wf, hf) = (w as f32, h as f32);
    match index % 5 {
        0 => {
            // Landscape poster: sky, sun, mountains, white margin.
            let mut c = Canvas::new(w as u32, h as u32, PAPER_WHITE);
            c.rect(20, 20, w - 20, h - 20, [110, 170, 225]);
            c.circle(wf * 0.75, hf * 0.3, 40.0, [250, 220, 90]);
            c.triangle(
                [(20.0, hf - 20.0), (wf * 0.35, hf * 0.3), (wf * 0.65, hf - 20.0)],
                [70, 90, 110],
            );
            c.triangle(
                [(wf * 0.4, hf - 20.0), (wf * 0.7, hf * 0.45), (wf - 20.0, hf - 20.0)],
                [50, 110, 70],
            );
            c.triangle(
                [(wf * 0.30, hf * 0.42), (wf * 0.35, hf * 0.3), (wf * 0.40, hf * 0.42)],
                PAPER_WHITE,
            );
            c.grain(0.03, 41);
            c.img
        }
        1 => {
            // Cereal-like pack: orange with diagonal stripes and a badge.
            let mut c = Canvas::new(w as u32, h as u32, [236, 120, 34]);
            for k in (-h..w).step_by(60) {
                c.line(k as f32, hf, (k + h) as f32, 0.0, 18.0, [250, 160, 60]);
            }
            c.circle(wf * 0.3, hf * 0.55, 110.0, PAPER_WHITE);
            c.circle(wf * 0.3, hf * 0.55, 80.0, [120, 40, 140]);
            c.rect(w / 2 + 20, 60, w - 40, 130, [120, 40, 140]);
            c.text_line(w / 2 + 20, 170, w - 40, 16, 43, PAPER_WHITE);
            c.text_line(w / 2 + 20, 200, w - 80, 16, 47, PAPER_WHITE);
            c.frame(0, 0, w, h, 10, [120, 40, 140]);
            c.grain(0.03, 53);
            c.img
        }
        2 => {
            // Teal pack with concentric rings and a black bar.
            let mut c = Canvas::new(w as u32, h as u32, [30, 150, 150]);
            for (i, r) in [150.0, 120.0, 90.0, 60.0, 30.0].iter().enumerate() {
                let col = if i % 2 == 0 { PAPER_WHITE } else { [220, 60, 80] };
                c.circle(wf * 0.62, hf * 0.5, *r, col);
            }
            c.rect(30, 30, 150, h - 30, [20, 20, 24]);
            c.text_line(46, 60, 134, 10, 61, PAPER_WHITE);
            c.grain(0.03, 67);
            c.img
        }
        3 => {
            // A notice sheet: white, heading bar, many text lines, a photo.
            let mut c = Canvas::new(w as u32, h as u32, [245, 245, 242]);
            c.rect(24, 24, w - 24, 70, [40, 60, 140]);
            for (i, y) in (96..h - 30).step_by(26).enumerate() {
                c.text_line(30, y, w / 2 + 40, 10, 70 + i as u32, INK);
            }
            c.rect(w / 2 + 70, 100, w - 30, h - 40, [150, 130, 110]);
            c.circle(wf * 0.8, hf * 0.5, 40.0, [200, 170, 140]);
            c.frame(0, 0, w, h, 4, [150, 150, 150]);
            c.grain(0.02, 71);
            c.img
        }
        _ => {
            // Abstract blocks in magenta / cyan / black.
            let mut c = Canvas::new(w as u32, h as u32, [230, 230, 235]);
            for i in 0..12 {
                let x0 = (hash2(i, 1, 83) * (wf - 120.0)) as i32;
                let y0 = (hash2(i, 2, 83) * (hf - 100.0)) as i32;
                let x1 = x0 + 60 + (hash2(i, 3, 83) * 120.0) as i32;
                let y1 = y0 + 40 + (hash2(i, 4, 83) * 100.0) as i32;
                let col = match i % 3 {
                    0 => [210, 40, 150],
                    1 => [40, 180, 220],
                    _ => [30, 30, 30],
                };
                c.rect(x0, y0, x1, y1, col);
            }
            c.grain(0.03, 89);
            c.img
        }
    }
}

/// Number of cells across a marker, including its one-cell white margin.
pub const MARKER_CELLS: u32 = 8;
const MARKER_CELL_PX: u32 = 16;

/// An AR-tag-like marker: a one-cell white margin, a one-cell black border
/// and a 4x4 binary code picked from `id` (never all white or all black).
pub fn generate_marker_texture(id: u32) -> RgbImage {
    let side = (MARKER_CELLS * MARKER_CELL_PX) as i32;
    let cell = MARKER_CELL_PX as i32;
    let mut c = Canvas::new(side as u32, side as u32, PAPER_WHITE);
    c.rect(cell, cell, side - cell, side - cell, [12, 12, 12]);
    let mut code = hash32(id.wrapping_mul(2654435761).wrapping_add(12345)) & 0xffff;
    if code.count_ones() < 4 || code.count_ones() > 12 {
        code ^= 0xa5a5;
    }
    for by in 0..4 {
        for bx in 0..4 {
            if code >> (by * 4 + bx) & 1 == 1 {
                let x0 = (2 + bx) * cell;
                let y0 = (2 + by) * cell;
                c.rect(x0, y0, x0 + cell, y0 + cell, PAPER_WHITE);
            }
        }
    }
    c.img
}

/// A tileable brick wall ([`BRICK_TEXTURE_SIZE`] px covering
/// [`BRICK_TILE_METRES`]): running bond, 0.20 x 0.065 m bricks with 10 mm
/// light mortar joints, each brick with its own shade. The strong straight
/// joints are what made the paper's CNN lose the target's edges.
pub fn generate_brick_texture() -> RgbImage {
    let n = BRICK_TEXTURE_SIZE;
    let px_per_m = n as f64 / BRICK_TILE_METRES;
    let mut img = RgbImage::new(n, n);
    let mortar = 0.010;
    for y in 0..n {
        for x in 0..n {
            let xm = (x as f64 + 0.5) / px_per_m;
            // Texture v grows downwards; courses are counted from the top.
            let ym = (y as f64 + 0.5) / px_per_m;
            let row = (ym / 0.075).floor() as i32;
            let offset = if row % 2 == 0 { 0.0 } else { 0.105 };
            let xs = (xm + offset).rem_euclid(BRICK_TILE_METRES);
            let col = (xs / 0.21).floor() as i32;
            let in_x = xs - col as f64 * 0.21;
            let in_y = ym - row as f64 * 0.075;
            let noise = value_noise(x as f32, y as f32, 4.0, (n / 4) as i32, 5) - 0.5;
            let rgb = if in_x < mortar || in_y < mortar {
                let k = 1.0 + 0.15 * noise;
                [clamp_u8(188.0 * k), clamp_u8(182.0 * k), clamp_u8(170.0 * k)]
            } else {
                let b = hash2(col, row, 99);
                let base = [150.0 + 40.0 * b, 60.0 + 25.0 * b, 42.0 + 15.0 * b];
                let dark = hash2(col, row, 7) < 0.15;
                let k = (if dark { 0.7 } else { 1.0 }) * (1.0 + 0.25 * noise);
                [clamp_u8(base[0] * k), clamp_u8(base[1] * k), clamp_u8(base[2] * k)]
            };
            img.put(x, y, rgb);
        }
    }
    img
}

/// A tileable plain painted wall: light warm grey with faint smooth blotches
/// and grain, so the wall is not perfectly uniform (a detector must not rely
/// on a flat background) but carries no edges.
pub fn generate_plain_wall_texture() -> RgbImage {
    let n = PLAIN_WALL_TEXTURE_SIZE;
    let mut img = RgbImage::new(n, n);
    let base = [212.0f32, 208.0, 198.0];
    for y in 0..n {
        for x in 0..n {
            let (fx, fy) = (x as f32, y as f32);
            // Two octaves of smooth noise hide the lattice of either one.
            let blotch = 0.6 * (value_noise(fx, fy, 64.0, (n / 64) as i32, 3) - 0.5)
                + 0.4 * (value_noise(fx + 17.0, fy + 29.0, 16.0, (n / 16) as i32, 5) - 0.5);
            let grain = value_noise(fx, fy, 2.0, (n / 2) as i32, 4) - 0.5;
            let k = 1.0 + 0.05 * blotch + 0.03 * grain;
            img.put(
                x,
                y,
                [clamp_u8(base[0] * k), clamp_u8(base[1] * k), clamp_u8(base[2] * k)],
            );
        }
    }
    img
}

/// A tileable floor: grey-brown 0.5 m tiles with dark grout and mottling.
pub fn generate_floor_texture() -> RgbImage {
    let n = FLOOR_TEXTURE_SIZE;
    let mut img = RgbImage::new(n, n);
    let half = n / 2;
    for y in 0..n {
        for x in 0..n {
            let grout = x % half < 2 || y % half < 2;
            let tile = hash2((x / half) as i32, (y / half) as i32, 13);
            let noise = value_noise(x as f32, y as f32, 8.0, (n / 8) as i32, 14) - 0.5;
            let rgb = if grout {
                [70, 66, 60]
            } else {
                let k = 0.9 + 0.15 * tile + 0.2 * noise;
                [clamp_u8(128.0 * k), clamp_u8(120.0 * k), clamp_u8(108.0 * k)]
            };
            img.put(x, y, rgb);
        }
    }
    img
}

/// The target print (cached; returns a copy).
pub fn target_texture() -> RgbImage {
    target_texture_ref().clone()
}

/// The cached target print, without copying.
pub fn target_texture_ref() -> &'static RgbImage {
    static CELL: OnceLock<RgbImage> = OnceLock::new();
    CELL.get_or_init(generate_target_texture)
}

/// Scales an RGB colour (helper for tints).
pub fn scale_rgb(rgb: [u8; 3], k: f32) -> [u8; 3] {
    shade(rgb, k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generators_are_deterministic() {
        assert_eq!(generate_target_texture(), generate_target_texture());
        assert_eq!(generate_brick_texture(), generate_brick_texture());
        assert_eq!(generate_marker_texture(3), generate_marker_texture(3));
        assert_ne!(generate_marker_texture(3), generate_marker_texture(4));
    }

    #[test]
    fn target_is_not_symmetric_under_rotation_or_flip() {
        let t = target_texture_ref();
        let (w, h) = (t.width, t.height);
        let mut diff_rot = 0u64;
        let mut diff_hflip = 0u64;
        let mut diff_vflip = 0u64;
        for y in 0..h {
            for x in 0..w {
                let a = t.get(x, y).unwrap_or_default();
                let d = |b: [u8; 3]| {
                    (0..3)
                        .map(|i| (a[i] as i32 - b[i] as i32).unsigned_abs() as u64)
                        .sum::<u64>()
                };
                diff_rot += d(t.get(w - 1 - x, h - 1 - y).unwrap_or_default());
                diff_hflip += d(t.get(w - 1 - x, y).unwrap_or_default());
                diff_vflip += d(t.get(x, h - 1 - y).unwrap_or_default());
            }
        }
        let n = (w * h) as u64;
        for d in [diff_rot, diff_hflip, diff_vflip] {
            assert!(d / n > 30, "mean abs difference {} too small", d / n);
        }
        // The top-left block is dark, the other three corners are not.
        let lum = |x: u32, y: u32| {
            t.get(x, y)
                .map(|p| p.iter().map(|&c| c as u32).sum::<u32>())
                .unwrap_or(0)
        };
        assert!(lum(60, 130) < 200);
        assert!(lum(w - 60, 40) > 300);
        assert!(lum(60, h - 40) > 300);
    }

    #[test]
    fn plain_wall_repeats_without_a_seam() {
        let t = generate_plain_wall_texture();
        let n = t.width;
        let col_diff = |a: u32, b: u32| -> u64 {
            (0..n)
                .map(|y| {
                    let p = t.get(a, y).unwrap_or_default();
                    let q = t.get(b, y).unwrap_or_default();
                    (0..3)
                        .map(|i| (p[i] as i32 - q[i] as i32).unsigned_abs() as u64)
                        .sum::<u64>()
                })
                .sum()
        };
        let seam = col_diff(n - 1, 0);
        let typical = (0..n - 1).map(|x| col_diff(x, x + 1)).sum::<u64>() / (n - 1) as u64;
        assert!(seam <= 3 * typical + 3 * n as u64, "seam {seam} vs typical {typical}");
    }
}
