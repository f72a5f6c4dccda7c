//! Sensor and video-stream artefacts of a drone camera, applied to rendered
//! frames: colour and gamma jitter, Gaussian noise, defocus and motion blur,
//! and JPEG compression (the Bebop streams H.264; JPEG's blocking and
//! ringing stand in for it).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::DatasetError;
use crate::image::RgbImage;

/// Applies a random mix of artefacts in place.
pub fn augment(image: &mut RgbImage, rng: &mut ChaCha8Rng) -> Result<(), DatasetError> {
    colour_jitter(image, rng);
    match rng.gen_range(0..10) {
        0..=2 => box_blur(image, 1),
        3 => box_blur(image, 2),
        4 | 5 => {
            let length = rng.gen_range(2..=6);
            let angle = rng.gen_range(0.0..std::f64::consts::PI);
            motion_blur(image, length, angle)
        }
        _ => {}
    }
    let sigma = rng.gen_range(0.0..7.0);
    gaussian_noise(image, sigma, rng);
    if rng.gen_bool(0.6) {
        let quality = rng.gen_range(25..=95);
        jpeg_round_trip(image, quality)?;
    }
    Ok(())
}

/// Per-channel gain, offset and a global gamma.
pub fn colour_jitter(image: &mut RgbImage, rng: &mut ChaCha8Rng) {
    let gain: [f32; 3] = std::array::from_fn(|_| rng.gen_range(0.85..1.15));
    let offset = rng.gen_range(-20.0..20.0f32);
    let gamma = rng.gen_range(0.7..1.4f32);
    let mut lut = [[0u8; 256]; 3];
    for (c, table) in lut.iter_mut().enumerate() {
        for (i, v) in table.iter_mut().enumerate() {
            let x = (i as f32 / 255.0).powf(gamma) * 255.0 * gain[c] + offset;
            *v = x.round().clamp(0.0, 255.0) as u8;
        }
    }
    for px in image.data.chunks_exact_mut(3) {
        for c in 0..3 {
            px[c] = lut[c][px[c] as usize];
        }
    }
}

/// Additive Gaussian noise of standard deviation `sigma` (0..255 units).
pub fn gaussian_noise(image: &mut RgbImage, sigma: f64, rng: &mut ChaCha8Rng) {
    if sigma <= 0.0 {
        return;
    }
    for v in image.data.iter_mut() {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen();
        let n = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        *v = (*v as f64 + sigma * n).round().clamp(0.0, 255.0) as u8;
    }
}

/// A (2r+1)^2 box blur (separable), edges clamped.
pub fn box_blur(image: &mut RgbImage, radius: usize) {
    if radius == 0 || image.width == 0 || image.height == 0 {
        return;
    }
    let (w, h) = (image.width as usize, image.height as usize);
    let mut tmp = vec![0u8; image.data.len()];
    box_pass(&image.data, &mut tmp, w, h, radius, true);
    box_pass(&tmp, &mut image.data, w, h, radius, false);
}

/// One 1-D pass of the box blur, along rows (`horizontal`) or columns.
fn box_pass(src: &[u8], dst: &mut [u8], w: usize, h: usize, radius: usize, horizontal: bool) {
    let r = radius as isize;
    let n = (2 * radius + 1) as u32;
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0u32;
                for k in -r..=r {
                    let (xx, yy) = if horizontal {
                        ((x as isize + k).clamp(0, w as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + k).clamp(0, h as isize - 1) as usize)
                    };
                    acc += src[(yy * w + xx) * 3 + c] as u32;
                }
                dst[(y * w + x) * 3 + c] = ((acc + n / 2) / n) as u8;
            }
        }
    }
}

/// Averages `length` samples along a line at `angle` (rad): the smear of a
/// camera moving during the exposure.
pub fn motion_blur(image: &mut RgbImage, length: usize, angle: f64) {
    if length < 2 || image.width == 0 || image.height == 0 {
        return;
    }
    let (w, h) = (image.width as isize, image.height as isize);
    let offsets: Vec<(isize, isize)> = (0..length)
        .map(|i| {
            let t = i as f64 - (length - 1) as f64 / 2.0;
            ((t * angle.cos()).round() as isize, (t * angle.sin()).round() as isize)
        })
        .collect();
    let src = image.data.clone();
    let n = offsets.len() as u32;
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0u32;
                for &(dx, dy) in &offsets {
                    let xx = (x + dx).clamp(0, w - 1);
                    let yy = (y + dy).clamp(0, h - 1);
                    acc += src[((yy * w + xx) * 3) as usize + c] as u32;
                }
                image.data[((y * w + x) * 3) as usize + c] = ((acc + n / 2) / n) as u8;
            }
        }
    }
}

/// Encodes as JPEG at `quality` (1-100) and decodes back.
pub fn jpeg_round_trip(image: &mut RgbImage, quality: u8) -> Result<(), DatasetError> {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality.clamp(1, 100))
        .encode(&image.data, image.width, image.height, image::ColorType::Rgb8)
        .map_err(|e| DatasetError::Encode(e.to_string()))?;
    let decoded = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map_err(|e| DatasetError::Encode(e.to_string()))?
        .to_rgb8();
    if decoded.width() != image.width || decoded.height() != image.height {
        return Err(DatasetError::Encode("JPEG round trip changed the size".into()));
    }
    image.data = decoded.into_raw();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn checker() -> RgbImage {
        let mut img = RgbImage::new(64, 48);
        for y in 0..48 {
            for x in 0..64 {
                let v = if (x / 8 + y / 8) % 2 == 0 { 220 } else { 30 };
                img.put(x, y, [v, v, v]);
            }
        }
        img
    }

    fn energy(img: &RgbImage) -> u64 {
        // Sum of squared horizontal differences: high for sharp edges
        // (a blur spreads an edge, which keeps the absolute sum but not the squared one).
        let w = img.width as usize * 3;
        img.data
            .chunks_exact(w)
            .map(|row| {
                row.windows(4)
                    .map(|p| (p[0] as i32 - p[3] as i32).pow(2) as u64)
                    .sum::<u64>()
            })
            .sum()
    }

    #[test]
    fn blurs_lower_edge_energy_and_keep_the_mean() {
        let img = checker();
        let mean = |i: &RgbImage| i.data.iter().map(|v| *v as u64).sum::<u64>() / i.data.len() as u64;
        for blur in [
            |i: &mut RgbImage| box_blur(i, 2),
            |i: &mut RgbImage| motion_blur(i, 5, 0.3),
        ] {
            let mut b = img.clone();
            blur(&mut b);
            assert!(energy(&b) < energy(&img) * 3 / 4);
            assert!((mean(&b) as i64 - mean(&img) as i64).abs() <= 3);
        }
    }

    #[test]
    fn noise_has_the_requested_spread_and_is_seeded() {
        let mut a = RgbImage::new(100, 100);
        a.data.iter_mut().for_each(|v| *v = 128);
        let mut b = a.clone();
        gaussian_noise(&mut a, 5.0, &mut ChaCha8Rng::seed_from_u64(1));
        gaussian_noise(&mut b, 5.0, &mut ChaCha8Rng::seed_from_u64(1));
        assert_eq!(a, b);
        let var = a.data.iter().map(|v| (*v as f64 - 128.0).powi(2)).sum::<f64>() / a.data.len() as f64;
        assert!((var.sqrt() - 5.0).abs() < 0.3, "std {}", var.sqrt());
    }

    #[test]
    fn jpeg_round_trip_keeps_the_size_and_roughly_the_content() {
        let mut img = checker();
        let orig = img.clone();
        jpeg_round_trip(&mut img, 30).unwrap();
        assert_eq!((img.width, img.height), (orig.width, orig.height));
        assert_ne!(img, orig);
        let mad = img
            .data
            .iter()
            .zip(orig.data.iter())
            .map(|(a, b)| (*a as i32 - *b as i32).unsigned_abs() as u64)
            .sum::<u64>()
            / img.data.len() as u64;
        assert!(mad < 25, "mean abs difference {mad}");
    }
}
