//! The classical detector: the paper's annotation route (grayscale, Canny,
//! then the quadrilateral) as a second implementation of the detector trait.
//! Edges are closed into contours, each simplified to a polygon; the largest
//! convex quadrilateral that passes the sanity checks is the target. It
//! cannot tell the target's own top-left from a rotation, so it orders the
//! corners as an upright target's.

use nalgebra::Point2;
use opencv::core::{Mat, Point, Size, Vector, BORDER_DEFAULT};
use opencv::imgproc;
use serde::{Deserialize, Serialize};

use super::decode::{check, order_upright, SanityConfig};
use super::preprocess::{PreprocessError, Preprocessor, RawImage};
use super::{CornerDetector, DetectError, DetectTimes, Detection, Frame};

/// Parameters of the edge and polygon steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClassicalConfig {
    pub canny_low: f64,
    pub canny_high: f64,
    /// Gaussian blur kernel (odd, px) before Canny.
    pub blur_kernel: i32,
    /// Polygon tolerance as a share of the contour's perimeter.
    pub poly_epsilon: f64,
    pub sanity: SanityConfig,
}

impl Default for ClassicalConfig {
    /// Canny 50/150 after a 5x5 blur, polygon tolerance 3 % of the perimeter.
    fn default() -> Self {
        Self {
            canny_low: 50.0,
            canny_high: 150.0,
            blur_kernel: 5,
            poly_epsilon: 0.03,
            sanity: SanityConfig::default(),
        }
    }
}

/// The Canny + quadrilateral detector.
#[derive(Default)]
pub struct ClassicalDetector {
    pub config: ClassicalConfig,
    rgb: Mat,
    gray: Mat,
    blurred: Mat,
    edges: Mat,
    /// Seconds the last `detect` took.
    last_decode_s: f64,
}

impl ClassicalDetector {
    pub fn new(config: ClassicalConfig) -> Self {
        Self {
            config,
            ..Self::default()
        }
    }

    /// Every convex quadrilateral found, largest first (pixels, upright order).
    pub fn quadrilaterals(&mut self, raw: &RawImage<'_>) -> Result<Vec<[Point2<f64>; 4]>, PreprocessError> {
        Preprocessor::to_rgb(raw, &mut self.rgb)?;
        imgproc::cvt_color(&self.rgb, &mut self.gray, imgproc::COLOR_RGB2GRAY, 0)?;
        let k = self.config.blur_kernel.max(1) | 1;
        imgproc::gaussian_blur(&self.gray, &mut self.blurred, Size::new(k, k), 0.0, 0.0, BORDER_DEFAULT)?;
        imgproc::canny(
            &self.blurred,
            &mut self.edges,
            self.config.canny_low,
            self.config.canny_high,
            3,
            false,
        )?;
        // Close one-pixel gaps so the target's outline is one contour.
        let kernel = imgproc::get_structuring_element(imgproc::MORPH_RECT, Size::new(3, 3), Point::new(-1, -1))?;
        let mut closed = Mat::default();
        imgproc::dilate(
            &self.edges,
            &mut closed,
            &kernel,
            Point::new(-1, -1),
            1,
            BORDER_DEFAULT,
            imgproc::morphology_default_border_value()?,
        )?;
        let mut contours = Vector::<Vector<Point>>::new();
        imgproc::find_contours(
            &closed,
            &mut contours,
            imgproc::RETR_LIST,
            imgproc::CHAIN_APPROX_SIMPLE,
            Point::new(0, 0),
        )?;
        let mut quads: Vec<(f64, [Point2<f64>; 4])> = Vec::new();
        for contour in contours.iter() {
            let perimeter = imgproc::arc_length(&contour, true)?;
            if perimeter < 60.0 {
                continue;
            }
            let mut poly = Vector::<Point>::new();
            imgproc::approx_poly_dp(&contour, &mut poly, self.config.poly_epsilon * perimeter, true)?;
            if poly.len() != 4 || !imgproc::is_contour_convex(&poly)? {
                continue;
            }
            let area = imgproc::contour_area(&poly, false)?;
            let pts: Vec<Point2<f64>> = poly.iter().map(|p| Point2::new(p.x as f64, p.y as f64)).collect();
            quads.push((area, order_upright([pts[0], pts[1], pts[2], pts[3]])));
        }
        quads.sort_by(|a, b| b.0.total_cmp(&a.0));
        Ok(quads.into_iter().map(|(_, q)| q).collect())
    }

    /// The best plausible quadrilateral of a raw frame.
    pub fn detect_raw(&mut self, raw: &RawImage<'_>) -> Result<Detection, DetectError> {
        let quads = self
            .quadrilaterals(raw)
            .map_err(|e| DetectError::BadImage(e.to_string()))?;
        let mut last_error = DetectError::TargetLost("no quadrilateral in the edge image".into());
        for q in quads {
            let det = Detection {
                corners: q,
                confidence: [1.0; 4],
                source: crate::perception::CornerSource::Detector,
            };
            match check(&det, raw.width, raw.height, &self.config.sanity) {
                Ok(()) => return Ok(det),
                Err(e) => last_error = e,
            }
        }
        Err(last_error)
    }
}

impl CornerDetector for ClassicalDetector {
    fn name(&self) -> &str {
        "classical"
    }

    fn detect(&mut self, frame: &Frame<'_>) -> Result<Detection, DetectError> {
        let image = frame.image.ok_or(DetectError::NoImage)?;
        let t = std::time::Instant::now();
        let result = self.detect_raw(&image);
        self.last_decode_s = t.elapsed().as_secs_f64();
        result
    }

    fn times(&self) -> DetectTimes {
        DetectTimes {
            decode: self.last_decode_s,
            ..DetectTimes::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::RgbImage;

    #[test]
    fn finds_a_dark_rectangle_on_a_light_background() {
        let mut img = RgbImage::new(640, 480);
        img.data.iter_mut().for_each(|v| *v = 230);
        for y in 150..300 {
            for x in 200..420 {
                img.put(x, y, [40, 60, 90]);
            }
        }
        let det = ClassicalDetector::default().detect(&Frame::rgb(0.0, &img)).unwrap();
        let expected = [(200.0, 150.0), (419.0, 150.0), (419.0, 299.0), (200.0, 299.0)];
        for (c, e) in det.corners.iter().zip(expected.iter()) {
            assert!((c.x - e.0).abs() <= 3.0 && (c.y - e.1).abs() <= 3.0, "{c:?} vs {e:?}");
        }
    }

    #[test]
    fn a_blank_image_is_a_lost_target_and_no_image_is_an_error() {
        let img = RgbImage::new(320, 240);
        let mut d = ClassicalDetector::default();
        let r = d.detect(&Frame::rgb(0.0, &img));
        assert!(matches!(r, Err(DetectError::TargetLost(_))));
        let r = d.detect(&Frame {
            stamp: 0.0,
            image: None,
            ground_truth: None,
        });
        assert_eq!(r, Err(DetectError::NoImage));
    }
}
