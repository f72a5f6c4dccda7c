//! ROS 1 shells (rosrust): message conversion and the two nodes. No math
//! lives here: the servo is [`crate::servo::ServoCore`], the plant
//! [`crate::plant::Plant`].
//!
//! Topics are relative (`bebop/image_raw`, `bebop/cmd_vel`, ...), so that a
//! node started in the root namespace uses bebop_autonomy's names, and a
//! launch file can push it into a namespace or remap it.

pub mod bag;
pub mod ibvs_node;
pub mod image_subscriber;
pub mod nodelay;
pub mod plant_node;
pub mod shell;
pub mod tcpros;

use std::time::{SystemTime, UNIX_EPOCH};

use nalgebra::{Isometry3, Point2};
use rosrust_msg::deep_ibvs::ServoState;
use rosrust_msg::geometry_msgs::{Point, Pose, Quaternion, Transform, TransformStamped, Twist, Vector3};
use rosrust_msg::sensor_msgs::{CameraInfo, Image};
use rosrust_msg::std_msgs::Header;

use crate::ibvs::PinholeCamera;
use crate::perception::preprocess::{Encoding, PreprocessError, RawImage};
use crate::servo::{CameraCalibration, ServoStep};

/// A ROS time from seconds (negative or non-finite: zero).
pub fn time_from_secs(t: f64) -> rosrust::Time {
    if !(t.is_finite() && t > 0.0) {
        return rosrust::Time::new();
    }
    rosrust::Time::from_nanos((t * 1e9).round() as i64)
}

pub fn secs(t: &rosrust::Time) -> f64 {
    t.sec as f64 + t.nsec as f64 * 1e-9
}

/// Wall-clock seconds since the epoch.
pub fn wall_secs() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Borrows a sensor_msgs/Image as the detector's input; the encoding is
/// checked here, sizes and steps by the detector.
pub fn raw_image(msg: &Image) -> Result<RawImage<'_>, PreprocessError> {
    raw_of(msg.width, msg.height, msg.step, &msg.encoding, &msg.data)
}

/// [`raw_image`] for an Image parsed in place off the wire.
pub fn raw_image_view<'a>(msg: &tcpros::ImageMessage<'a>) -> Result<RawImage<'a>, PreprocessError> {
    raw_of(msg.width, msg.height, msg.step, msg.encoding, msg.data)
}

fn raw_of<'a>(
    width: u32,
    height: u32,
    step: u32,
    encoding: &str,
    data: &'a [u8],
) -> Result<RawImage<'a>, PreprocessError> {
    Ok(RawImage {
        width,
        height,
        step: step as usize,
        encoding: Encoding::parse(encoding)?,
        data,
    })
}

/// The fields of a sensor_msgs/CameraInfo the servo reads; checked by
/// [`CameraCalibration::lens`].
pub fn calibration_from_info(info: &CameraInfo) -> CameraCalibration {
    CameraCalibration {
        width: info.width,
        height: info.height,
        distortion_model: info.distortion_model.clone(),
        d: info.D.clone(),
        k: info.K,
        p: info.P,
    }
}

/// A sensor_msgs/CameraInfo for an undistorted pinhole camera.
pub fn camera_info(camera: &PinholeCamera, header: Header) -> CameraInfo {
    let (fx, fy, cx, cy) = (camera.fx, camera.fy, camera.cx, camera.cy);
    CameraInfo {
        header,
        width: camera.width,
        height: camera.height,
        distortion_model: "plumb_bob".into(),
        D: vec![0.0; 5],
        K: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        ..Default::default()
    }
}

/// A geometry_msgs/Twist from the four cmd_vel fields.
pub fn twist(fields: &[f64; 4]) -> Twist {
    Twist {
        linear: Vector3 {
            x: fields[0],
            y: fields[1],
            z: fields[2],
        },
        angular: Vector3 {
            x: 0.0,
            y: 0.0,
            z: fields[3],
        },
    }
}

/// The four cmd_vel fields of a Twist (angular.x/y are not commandable).
pub fn twist_fields(t: &Twist) -> [f64; 4] {
    [t.linear.x, t.linear.y, t.linear.z, t.angular.z]
}

pub fn pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose {
        position: Point { x: t.x, y: t.y, z: t.z },
        orientation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

pub fn transform_stamped(iso: &Isometry3<f64>, header: Header, child: &str) -> TransformStamped {
    let p = pose(iso);
    TransformStamped {
        header,
        child_frame_id: child.into(),
        transform: Transform {
            translation: Vector3 {
                x: p.position.x,
                y: p.position.y,
                z: p.position.z,
            },
            rotation: p.orientation,
        },
    }
}

/// deep_ibvs/ServoState for one step; `header` is the image's.
pub fn servo_state(step: &ServoStep, header: Header, image_age: f64) -> ServoState {
    ServoState {
        header,
        status: step.status as u8,
        status_text: step.status_text.clone(),
        current_corners: step.current_corners,
        desired_corners: step.desired_corners,
        confidence: step.confidence,
        error: step.error,
        error_norm: step.error_norm,
        condition_number: step.condition_number,
        depths: step.depths,
        lambda: step.lambda,
        body_twist: twist(&step.body_twist),
        command: twist(&step.command),
        latency_convert: step.latency.convert,
        latency_preprocess: step.latency.preprocess,
        latency_infer: step.latency.infer,
        latency_decode: step.latency.decode,
        latency_control: step.latency.control,
        latency_total: step.latency.total,
        image_age,
    }
}

/// Reads every parameter in the node's private namespace into a JSON map
/// (for [`crate::servo::ServoParams::from_json_map`]).
pub fn private_params() -> serde_json::Map<String, serde_json::Value> {
    let mut map = serde_json::Map::new();
    let prefix = format!("{}/", rosrust::name());
    let names = rosrust::parameters().unwrap_or_default();
    for name in names {
        let Some(key) = name.strip_prefix(&prefix) else {
            continue;
        };
        if key.contains('/') {
            continue;
        }
        if let Some(value) = rosrust::param(&name).and_then(|p| p.get_raw().ok()) {
            map.insert(key.to_string(), xmlrpc_to_json(value));
        }
    }
    map
}

fn xmlrpc_to_json(v: xml_rpc::Value) -> serde_json::Value {
    use xml_rpc::Value as X;
    match v {
        X::Int(i) => i.into(),
        X::Bool(b) => b.into(),
        X::String(s) => s.into(),
        X::Double(d) => serde_json::Number::from_f64(d).map_or(serde_json::Value::Null, serde_json::Value::Number),
        X::DateTime(d) => d.into(),
        X::Base64(b) => b.into_iter().map(serde_json::Value::from).collect(),
        X::Array(a) => a.into_iter().map(xmlrpc_to_json).collect(),
        X::Struct(s) => s.into_iter().map(|(k, v)| (k, xmlrpc_to_json(v))).collect(),
    }
}

/// ~debug_image for a step: the frame with the servo's view drawn, only
/// for a frame the servo accepted (a rejected one may lie about its size,
/// up to gigabytes, and is never converted); `None` otherwise.
pub fn debug_image(header: &Header, raw: &RawImage<'_>, step: &ServoStep) -> Option<Image> {
    use opencv::prelude::*;
    if !step.status.is_servoing() {
        return None;
    }
    let mut rgb = opencv::core::Mat::default();
    crate::perception::preprocess::Preprocessor::to_rgb(raw, &mut rgb).ok()?;
    let mut data = rgb.data_bytes().ok()?.to_vec();
    draw_servo_overlay(&mut data, raw.width, raw.height, step);
    Some(Image {
        header: header.clone(),
        height: raw.height,
        width: raw.width,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: raw.width * 3,
        data,
    })
}

/// Draws the servo's view on `rgb` (tightly packed RGB8): the desired
/// corners as hollow squares, the current ones as dots, and the error as a
/// line from each current corner to its desired one.
pub fn draw_servo_overlay(rgb: &mut [u8], width: u32, height: u32, step: &ServoStep) {
    let mut put = |x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as u32) < width && (y as u32) < height {
            let i = (y as usize * width as usize + x as usize) * 3;
            if let Some(px) = rgb.get_mut(i..i + 3) {
                px.copy_from_slice(&c);
            }
        }
    };
    let corner = |v: &[f64; 8], i: usize| Point2::new(v[2 * i], v[2 * i + 1]);
    const COLOURS: [[u8; 3]; 4] = [[255, 0, 0], [0, 220, 0], [0, 80, 255], [255, 220, 0]];
    for (i, colour) in COLOURS.iter().enumerate() {
        let d = corner(&step.desired_corners, i);
        if d.x.is_finite() && d.y.is_finite() {
            for k in -5..=5 {
                for (dx, dy) in [(k, -5), (k, 5), (-5, k), (5, k)] {
                    put(d.x.round() as i64 + dx, d.y.round() as i64 + dy, *colour);
                }
            }
        }
        let c = corner(&step.current_corners, i);
        if !(c.x.is_finite() && c.y.is_finite()) {
            continue;
        }
        if d.x.is_finite() && d.y.is_finite() {
            let n = ((d - c).norm().ceil() as usize).clamp(1, 2000);
            for k in 0..=n {
                let p = c + (d - c) * (k as f64 / n as f64);
                put(p.x.round() as i64, p.y.round() as i64, [255, 255, 255]);
            }
        }
        for dy in -3i64..=3 {
            for dx in -3i64..=3 {
                if dx * dx + dy * dy <= 9 {
                    put(c.x.round() as i64 + dx, c.y.round() as i64 + dy, *colour);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::servo::ServoStatus;

    #[test]
    fn the_debug_image_is_drawn_only_for_accepted_frames() {
        let data = vec![77u8; 64 * 48 * 3];
        let raw = RawImage::rgb8(64, 48, &data);
        let desired = [
            Point2::new(10.0, 10.0),
            Point2::new(50.0, 10.0),
            Point2::new(50.0, 40.0),
            Point2::new(10.0, 40.0),
        ];
        let mut step = ServoStep::hover(1.0, ServoStatus::Ok, "", &desired);
        let img = debug_image(&Header::default(), &raw, &step).expect("an accepted frame is drawn");
        assert_eq!((img.width, img.height, img.data.len()), (64, 48, 64 * 48 * 3));
        assert!(img.data.iter().any(|v| *v != 77), "the desired corners are drawn");
        for status in [
            ServoStatus::BadImage,
            ServoStatus::TargetLost,
            ServoStatus::LawError,
            ServoStatus::BadParameter,
        ] {
            step.status = status;
            assert!(debug_image(&Header::default(), &raw, &step).is_none(), "{status:?}");
        }
        // Even a lying header of an accepted status is not converted.
        step.status = ServoStatus::Ok;
        let lying = RawImage {
            width: 16384,
            height: 16384,
            step: 16384 * 3,
            ..raw
        };
        assert!(debug_image(&Header::default(), &lying, &step).is_none());
    }
}
