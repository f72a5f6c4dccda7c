//! `deep_ibvs law`: the servo law over JSON lines, for scripting and for
//! cross-checking against other implementations.

use nalgebra::{Point2, Rotation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::ibvs::camera::{optical_to_flu_rotation, CameraMount, PinholeCamera};
use crate::ibvs::depth::{corner_depths, DepthMode};
use crate::ibvs::features::normalize_corners;
use crate::ibvs::{Corners, Gain, InteractionKind, LawConfig, Reduction, ServoInput};

/// One number for every corner, or one each.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum DepthSpec {
    One(f64),
    Four([f64; 4]),
}

impl DepthSpec {
    fn values(&self) -> [f64; 4] {
        match *self {
            DepthSpec::One(z) => [z; 4],
            DepthSpec::Four(z) => z,
        }
    }
}

/// A number is the paper's constant gain; an object is the adaptive gain.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum GainSpec {
    Constant(f64),
    Adaptive {
        at_zero: f64,
        at_infinity: f64,
        slope_at_zero: f64,
    },
}

/// A rigid transform as position and roll/pitch/yaw.
#[derive(Debug, Clone, Deserialize)]
pub struct TransformSpec {
    pub xyz: [f64; 3],
    pub rpy: [f64; 3],
}

/// One input line.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LawRequest {
    pub corners: [[f64; 2]; 4],
    pub desired: [[f64; 2]; 4],
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Depth of the current corners (m).
    pub depth: Option<DepthSpec>,
    /// Depth of the desired corners; defaults to `depth`, or to the pose of
    /// the desired corners when `target_size` is given.
    pub desired_depth: Option<DepthSpec>,
    /// Target width and height (m): depths from the planar pose.
    pub target_size: Option<[f64; 2]>,
    pub gain: Option<GainSpec>,
    /// bT_c: the camera optical frame's pose in the body frame (as a tf
    /// from base_link to the optical frame). Default: DESIGN's mount.
    pub camera_to_body: Option<TransformSpec>,
    pub interaction: Option<InteractionKind>,
    pub reduction: Option<Reduction>,
    pub roll: Option<f64>,
    pub pitch: Option<f64>,
}

/// One output line.
#[derive(Debug, Clone, Serialize)]
pub struct LawResponse {
    pub camera_twist: [f64; 6],
    pub body_twist: [f64; 4],
    pub error_norm: f64,
    pub condition_number: f64,
    pub lambda: f64,
    pub depths: [f64; 4],
    pub desired_depths: [f64; 4],
}

fn to_corners(p: &[[f64; 2]; 4]) -> Corners {
    p.map(|[u, v]| Point2::new(u, v))
}

/// The camera mount whose full rotation is `rpy` (bT_c as a tf gives it).
fn mount_from_full(spec: &TransformSpec) -> CameraMount {
    let full = UnitQuaternion::from_euler_angles(spec.rpy[0], spec.rpy[1], spec.rpy[2]);
    let optical = UnitQuaternion::from_rotation_matrix(&optical_to_flu_rotation());
    let extra = full * optical.inverse();
    let (r, p, y) = Rotation3::from(extra).euler_angles();
    CameraMount {
        translation: spec.xyz,
        rpy: [r, p, y],
    }
}

/// Evaluates one request.
pub fn evaluate(req: &LawRequest) -> Result<LawResponse, String> {
    let camera = PinholeCamera::new(0, 0, req.fx, req.fy, req.cx, req.cy).map_err(|e| e.to_string())?;
    let current = normalize_corners(&camera, &to_corners(&req.corners));
    let desired = normalize_corners(&camera, &to_corners(&req.desired));
    let (depths, desired_depths) = match (&req.target_size, &req.depth) {
        (Some([w, h]), _) => {
            let mode = DepthMode::TargetSize {
                width: *w,
                height: *h,
                fallback: f64::NAN,
            };
            let current_z = match &req.depth {
                Some(d) => d.values(),
                None => corner_depths(&current, &mode).map_err(|e| format!("current corners: {e}"))?,
            };
            let desired_z = match &req.desired_depth {
                Some(d) => d.values(),
                None => corner_depths(&desired, &mode).map_err(|e| format!("desired corners: {e}"))?,
            };
            (current_z, desired_z)
        }
        (None, Some(d)) => (d.values(), req.desired_depth.as_ref().unwrap_or(d).values()),
        (None, None) => return Err("either `depth` or `target_size` is required".into()),
    };
    let gain = match req.gain {
        None => Gain::default(),
        Some(GainSpec::Constant(lambda)) => Gain::Constant { lambda },
        Some(GainSpec::Adaptive {
            at_zero,
            at_infinity,
            slope_at_zero,
        }) => Gain::Adaptive {
            at_zero,
            at_infinity,
            slope_at_zero,
        },
    };
    let law = LawConfig {
        gain,
        interaction: req.interaction.unwrap_or_default(),
        reduction: req.reduction.unwrap_or_default(),
        camera_mount: req.camera_to_body.as_ref().map(mount_from_full).unwrap_or_default(),
        ..LawConfig::default()
    };
    law.validate().map_err(|e| e.to_string())?;
    let out = law
        .compute(&ServoInput {
            current,
            desired,
            current_depths: depths,
            desired_depths,
            roll: req.roll.unwrap_or(0.0),
            pitch: req.pitch.unwrap_or(0.0),
        })
        .map_err(|e| e.to_string())?;
    let mut camera_twist = [0.0; 6];
    camera_twist.copy_from_slice(out.camera_twist.as_slice());
    Ok(LawResponse {
        camera_twist,
        body_twist: [
            out.body_twist[0],
            out.body_twist[1],
            out.body_twist[2],
            out.body_twist[3],
        ],
        error_norm: out.error_norm,
        condition_number: out.condition_number,
        lambda: out.lambda,
        depths,
        desired_depths,
    })
}

/// Turns one input line into one output line (never fails: problems become
/// `{"error": ..., "line": n}`).
pub fn process_line(line: &str, line_number: usize) -> String {
    let result = serde_json::from_str::<LawRequest>(line)
        .map_err(|e| format!("bad JSON: {e}"))
        .and_then(|req| evaluate(&req));
    match result {
        Ok(resp) => serde_json::to_string(&resp)
            .unwrap_or_else(|e| json!({"error": e.to_string(), "line": line_number}).to_string()),
        Err(e) => json!({ "error": e, "line": line_number }).to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"corners":[[200,150],[420,160],[410,320],[210,300]],"desired":[[221,174],[419,174],[419,306],[221,306]],"fx":462.137,"fy":462.137,"cx":320,"cy":240,"depth":0.8}"#;

    #[test]
    fn good_line_gives_twists() {
        let out: serde_json::Value = serde_json::from_str(&process_line(GOOD, 1)).unwrap();
        assert_eq!(out["camera_twist"].as_array().unwrap().len(), 6);
        assert_eq!(out["body_twist"].as_array().unwrap().len(), 4);
        assert!(out["error_norm"].as_f64().unwrap() > 0.0);
    }

    #[test]
    fn bad_lines_give_error_lines() {
        for (line, needle) in [
            ("{not json", "bad JSON"),
            (&GOOD.replace("\"depth\":0.8", "\"depth\":-1"), "depth"),
            (&GOOD.replace("\"depth\":0.8", "\"depth\":0"), "depth"),
            (&GOOD.replace("462.137,\"fy\"", "0,\"fy\""), "intrinsics"),
            (&GOOD.replace(",\"depth\":0.8", ""), "required"),
            (
                &GOOD.replace("[[200,150],[420,160],[410,320],[210,300]]", "[[1,1],[1,1],[1,1],[1,1]]"),
                "degenerate",
            ),
        ] {
            let out: serde_json::Value = serde_json::from_str(&process_line(line, 7)).unwrap();
            let msg = out["error"].as_str().unwrap_or_default().to_string();
            assert!(msg.contains(needle), "{line}: {msg}");
            assert_eq!(out["line"], 7);
        }
    }

    #[test]
    fn full_tf_mount_equals_default_mount() {
        // The ROS optical-frame convention: rpy (-pi/2, 0, -pi/2).
        let h = std::f64::consts::FRAC_PI_2;
        let m = mount_from_full(&TransformSpec {
            xyz: [0.1, 0.0, 0.0],
            rpy: [-h, 0.0, -h],
        });
        let a = m.body_from_camera();
        let b = CameraMount::default().body_from_camera();
        assert!(a.rotation.angle_to(&b.rotation) < 1e-12);
    }
}
