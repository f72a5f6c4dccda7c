//! A camera_info's fields, checked before the servo trusts them.
//!
//! A driver that restarts, a bag from another camera or a hostile
//! publisher can send any numbers; accepted blindly they would either
//! reject every good frame that follows (a size of 4294967295) or silently
//! bend the features (NaN, a negative focal length, an ignored distortion).
//! So a camera_info is taken only when its size is that of a real camera
//! and its intrinsics are finite and positive; otherwise the servo keeps
//! the last good one.
//!
//! Which matrix describes the stream (REP 104): `K` and `D` describe the
//! raw image, `P` the rectified one. For `bebop/image_raw` (the default)
//! the servo uses `K` and undistorts the detected corners with `D`; for a
//! rectified stream (`~rectified: true`, e.g. `image_rect` from
//! image_proc) it uses `P`'s intrinsics and no distortion.

use crate::ibvs::PinholeCamera;
use crate::perception::undistort::Lens;

use super::ServoError;

/// The largest image side the servo accepts from a camera_info, px.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// The smallest, px (the network's input is 160 x 120).
pub const MIN_IMAGE_SIDE: u32 = 16;

/// The fields of sensor_msgs/CameraInfo the servo reads.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    pub width: u32,
    pub height: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    /// Row-major 3x3.
    pub k: [f64; 9],
    /// Row-major 3x4.
    pub p: [f64; 12],
}

fn check_intrinsics(
    which: &str,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: u32,
    height: u32,
) -> Result<(), ServoError> {
    let bad = |what: String| Err(ServoError::Camera(format!("{which}: {what}")));
    if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) {
        return bad(format!("non-finite intrinsics fx {fx} fy {fy} cx {cx} cy {cy}"));
    }
    if !(fx > 0.0 && fy > 0.0) {
        return bad(format!("focal lengths must be > 0 (fx {fx}, fy {fy})"));
    }
    // A focal length of a hundredth or a hundred times the image is no
    // camera a drone carries.
    let side = width.max(height) as f64;
    if fx.max(fy) > 100.0 * side || fx.min(fy) < side / 100.0 {
        return bad(format!(
            "focal lengths fx {fx} fy {fy} implausible for a {width}x{height} image"
        ));
    }
    if !(0.0..=width as f64).contains(&cx) || !(0.0..=height as f64).contains(&cy) {
        return bad(format!(
            "principal point ({cx}, {cy}) outside the {width}x{height} image"
        ));
    }
    Ok(())
}

impl CameraCalibration {
    /// The lens this camera_info describes, for a raw stream
    /// (`rectified = false`: K and D) or a rectified one (P, no
    /// distortion); an error says which field is wrong.
    pub fn lens(&self, rectified: bool) -> Result<Lens, ServoError> {
        let (w, h) = (self.width, self.height);
        let plausible = MIN_IMAGE_SIDE..=MAX_IMAGE_SIDE;
        if !plausible.contains(&w) || !plausible.contains(&h) {
            return Err(ServoError::Camera(format!(
                "image size {w}x{h} (each side must be {MIN_IMAGE_SIDE}..={MAX_IMAGE_SIDE})"
            )));
        }
        if rectified {
            let p = &self.p;
            check_intrinsics("P", p[0], p[5], p[2], p[6], w, h)?;
            let camera =
                PinholeCamera::new(w, h, p[0], p[5], p[2], p[6]).map_err(|e| ServoError::Camera(e.to_string()))?;
            return Ok(Lens::pinhole(camera));
        }
        let k = &self.k;
        check_intrinsics("K", k[0], k[4], k[2], k[5], w, h)?;
        let camera = PinholeCamera::new(w, h, k[0], k[4], k[2], k[5]).map_err(|e| ServoError::Camera(e.to_string()))?;
        Lens::new(camera, &self.distortion_model, &self.d).map_err(|e| ServoError::Camera(format!("D: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::undistort::DistortionModel;
    use proptest::prelude::*;

    /// The Bebop 2's calibration (DESIGN section 2) with a typical lens.
    fn bebop() -> CameraCalibration {
        CameraCalibration {
            width: 856,
            height: 480,
            distortion_model: "plumb_bob".into(),
            d: vec![-0.0015, 0.0083, -0.0002, 0.0009, 0.0],
            k: [537.3, 0.0, 427.3, 0.0, 527.0, 240.2, 0.0, 0.0, 1.0],
            p: [539.0, 0.0, 428.0, 0.0, 0.0, 529.0, 241.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        }
    }

    #[test]
    fn a_real_calibration_is_taken_with_its_distortion() {
        let lens = bebop().lens(false).unwrap();
        assert_eq!((lens.camera.fx, lens.camera.cy), (537.3, 240.2));
        assert_eq!(lens.model, DistortionModel::PlumbBob);
        let rect = bebop().lens(true).unwrap();
        assert_eq!((rect.camera.fx, rect.camera.cx), (539.0, 428.0));
        assert_eq!(
            rect.model,
            DistortionModel::None,
            "a rectified stream has no distortion"
        );
    }

    #[test]
    fn lying_sizes_and_intrinsics_are_rejected_with_the_field() {
        let cases: Vec<(CameraCalibration, &str)> = vec![
            (
                CameraCalibration {
                    width: u32::MAX,
                    height: u32::MAX,
                    ..bebop()
                },
                "image size",
            ),
            (CameraCalibration { width: 0, ..bebop() }, "image size"),
            (
                CameraCalibration {
                    k: [f64::NAN, 0.0, 427.3, 0.0, 527.0, 240.2, 0.0, 0.0, 1.0],
                    ..bebop()
                },
                "K",
            ),
            (
                CameraCalibration {
                    k: [-537.3, 0.0, 427.3, 0.0, 527.0, 240.2, 0.0, 0.0, 1.0],
                    ..bebop()
                },
                "K",
            ),
            (
                CameraCalibration {
                    k: [537.3, 0.0, 9000.0, 0.0, 527.0, 240.2, 0.0, 0.0, 1.0],
                    ..bebop()
                },
                "principal point",
            ),
            (
                CameraCalibration {
                    k: [1e9, 0.0, 427.3, 0.0, 1e9, 240.2, 0.0, 0.0, 1.0],
                    ..bebop()
                },
                "implausible",
            ),
            (
                CameraCalibration {
                    d: vec![0.1, f64::INFINITY, 0.0, 0.0, 0.0],
                    ..bebop()
                },
                "D",
            ),
            (
                CameraCalibration {
                    distortion_model: "fisheye".into(),
                    ..bebop()
                },
                "D",
            ),
        ];
        for (info, needle) in cases {
            let err = info.lens(false).unwrap_err().to_string();
            assert!(err.contains(needle), "{info:?}: {err}");
        }
        let zero_p = CameraCalibration {
            p: [0.0; 12],
            ..bebop()
        };
        assert!(zero_p.lens(true).unwrap_err().to_string().contains("P"));
    }

    proptest! {
        /// Whatever the numbers, an accepted calibration is one the law
        /// can use: finite, positive, inside its image.
        #[test]
        fn anything_accepted_is_usable(
            width in prop_oneof![Just(0u32), Just(u32::MAX), 1u32..20_000],
            height in prop_oneof![Just(0u32), Just(u32::MAX), 1u32..20_000],
            k in proptest::array::uniform9(prop_oneof![any::<f64>(), -1e4f64..1e4]),
            d in proptest::collection::vec(prop_oneof![any::<f64>(), -1.0f64..1.0], 0..10),
            model in prop_oneof![Just("plumb_bob".to_string()), Just("rational_polynomial".to_string()), ".{0,12}"],
            rectified in any::<bool>(),
        ) {
            let mut p = [0.0; 12];
            p[..3].copy_from_slice(&k[..3]);
            p[4..7].copy_from_slice(&k[3..6]);
            let info = CameraCalibration { width, height, distortion_model: model, d, k, p };
            if let Ok(lens) = info.lens(rectified) {
                let c = lens.camera;
                prop_assert!(c.fx > 0.0 && c.fy > 0.0 && c.fx.is_finite() && c.fy.is_finite());
                prop_assert!(c.cx >= 0.0 && c.cx <= c.width as f64 && c.cy >= 0.0 && c.cy <= c.height as f64);
                prop_assert!(c.width <= MAX_IMAGE_SIDE && c.height <= MAX_IMAGE_SIDE);
                prop_assert!(lens.coefficients.iter().all(|v| v.is_finite()));
            }
        }
    }
}
