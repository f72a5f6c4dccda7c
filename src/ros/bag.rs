//! Reading recorded bags (no ROS master needed): the messages of chosen
//! topics, decoded into rosrust_msg types, in recording order.

use std::collections::HashMap;
use std::path::Path;

use rosbag::{ChunkRecord, MessageRecord, RosBag};
use rosrust::RosMsg;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum BagError {
    #[error("cannot read bag {path}: {reason}")]
    Read { path: String, reason: String },
    #[error("bag {path}: topic {topic} holds {found}, expected {expected}")]
    WrongType {
        path: String,
        topic: String,
        found: String,
        expected: String,
    },
    #[error("bag {path}: cannot decode a message on {topic}: {reason}")]
    Decode {
        path: String,
        topic: String,
        reason: String,
    },
}

/// One message as recorded: the bag's receive time (ns) and its bytes.
#[derive(Debug, Clone)]
pub struct RawBagMessage {
    pub topic: String,
    pub message_type: String,
    pub time_ns: u64,
    pub data: Vec<u8>,
}

/// Every message on `topics` (all topics when empty), in recording order.
pub fn read_raw(path: &Path, topics: &[&str]) -> Result<Vec<RawBagMessage>, BagError> {
    let err = |reason: String| BagError::Read {
        path: path.display().to_string(),
        reason,
    };
    let bag = RosBag::new(path).map_err(|e| err(e.to_string()))?;
    let mut connections: HashMap<u32, (String, String)> = HashMap::new();
    let mut out = Vec::new();
    for record in bag.chunk_records() {
        let ChunkRecord::Chunk(chunk) = record.map_err(|e| err(e.to_string()))? else {
            continue;
        };
        for msg in chunk.messages() {
            match msg.map_err(|e| err(e.to_string()))? {
                MessageRecord::Connection(conn) => {
                    connections.insert(conn.id, (conn.topic.to_string(), conn.tp.to_string()));
                }
                MessageRecord::MessageData(data) => {
                    let Some((topic, tp)) = connections.get(&data.conn_id) else {
                        continue;
                    };
                    if topics.is_empty() || topics.contains(&topic.as_str()) {
                        out.push(RawBagMessage {
                            topic: topic.clone(),
                            message_type: tp.clone(),
                            time_ns: data.time,
                            data: data.data.to_vec(),
                        });
                    }
                }
            }
        }
    }
    // Chunks are written in time order, but be safe for merged bags.
    out.sort_by_key(|m| m.time_ns);
    Ok(out)
}

/// Decodes one recorded message as `T` (its type is checked).
pub fn decode_one<T: RosMsg + rosrust::Message>(path: &Path, m: &RawBagMessage) -> Result<T, BagError> {
    let expected = T::msg_type();
    if m.message_type != expected {
        return Err(BagError::WrongType {
            path: path.display().to_string(),
            topic: m.topic.clone(),
            found: m.message_type.clone(),
            expected,
        });
    }
    // Bag records hold the bare message (decode_slice expects a length prefix).
    T::decode(m.data.as_slice()).map_err(|e| BagError::Decode {
        path: path.display().to_string(),
        topic: m.topic.clone(),
        reason: e.to_string(),
    })
}

/// Decodes the messages of one topic as `T`, with their receive times (ns).
pub fn decode<T: RosMsg + rosrust::Message>(
    path: &Path,
    messages: &[RawBagMessage],
    topic: &str,
) -> Result<Vec<(u64, T)>, BagError> {
    messages
        .iter()
        .filter(|m| m.topic == topic)
        .map(|m| decode_one(path, m).map(|v| (m.time_ns, v)))
        .collect()
}

/// One image of a bag replayed through the servo: what `ibvs_node` would
/// have published for it (the golden files of rosbag_tests/ hold these).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReplayedStep {
    /// Header stamp of the image, seconds.
    pub stamp: f64,
    pub status: u8,
    /// cmd_vel fields (linear.x, linear.y, linear.z, angular.z).
    pub command: [f64; 4],
    /// Current corners, pixels (null when lost).
    pub corners: Vec<Option<f64>>,
    pub error_norm: Option<f64>,
}

/// Feeds every image of `image_topic` (sensor_msgs/Image or
/// sensor_msgs/CompressedImage, told by the bag's own type) and every
/// camera_info of `info_topic`, in recording order, through a servo built
/// from `params`, as `ibvs_node` does, and returns one step per image.
pub fn replay(
    path: &Path,
    params: &crate::servo::ServoParams,
    image_topic: &str,
    info_topic: &str,
) -> Result<Vec<ReplayedStep>, String> {
    use rosrust_msg::sensor_msgs::CameraInfo;
    let raw = read_raw(path, &[image_topic, info_topic]).map_err(|e| e.to_string())?;
    let config = params.to_config().map_err(|e| e.to_string())?;
    let mut core = crate::servo::ServoCore::new(config).map_err(|e| e.to_string())?;
    let finite = |v: f64| v.is_finite().then_some(v);
    let mut out = Vec::new();
    for m in &raw {
        if m.topic == info_topic {
            let info: CameraInfo = decode_one(path, m).map_err(|e| e.to_string())?;
            // Rejected intrinsics keep the last good ones, as in the node.
            if let Ok(lens) = super::calibration_from_info(&info).lens(params.rectified) {
                let _ = core.set_lens(lens);
            }
            continue;
        }
        let step = replay_image(path, m, &mut core)?;
        out.push(ReplayedStep {
            stamp: step.stamp,
            status: step.status as u8,
            command: step.command,
            corners: step.current_corners.iter().map(|v| finite(*v)).collect(),
            error_norm: finite(step.error_norm),
        });
    }
    Ok(out)
}

/// One recorded image, raw or compressed, through the servo.
fn replay_image(
    path: &Path,
    m: &RawBagMessage,
    core: &mut crate::servo::ServoCore,
) -> Result<crate::servo::ServoStep, String> {
    use crate::perception::Frame;
    use crate::servo::{Measured, ServoStatus};
    use rosrust_msg::sensor_msgs::{CompressedImage, Image};
    let frame = |stamp: f64, image| Frame {
        stamp,
        image: Some(image),
        ground_truth: None,
    };
    if m.message_type == <CompressedImage as rosrust::Message>::msg_type() {
        let msg: CompressedImage = decode_one(path, m).map_err(|e| e.to_string())?;
        let stamp = super::secs(&msg.header.stamp);
        let (w, h) = (core.camera().width, core.camera().height);
        return Ok(
            match crate::perception::compressed::decode_compressed(&msg.data, w, h) {
                Ok(d) => core.step(&frame(stamp, d.raw()), &Measured::default()),
                Err(e) => core.hover(stamp, ServoStatus::BadImage, e.to_string()),
            },
        );
    }
    let image: Image = decode_one(path, m).map_err(|e| e.to_string())?;
    let stamp = super::secs(&image.header.stamp);
    Ok(match super::raw_image(&image) {
        Ok(r) => core.step(&frame(stamp, r), &Measured::default()),
        Err(e) => core.hover(stamp, ServoStatus::BadImage, e.to_string()),
    })
}
