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

/// Decodes the messages of one topic as `T` (its type is checked).
pub fn decode<T: RosMsg + rosrust::Message>(
    path: &Path,
    messages: &[RawBagMessage],
    topic: &str,
) -> Result<Vec<(u64, T)>, BagError> {
    let expected = T::msg_type();
    messages
        .iter()
        .filter(|m| m.topic == topic)
        .map(|m| {
            if m.message_type != expected {
                return Err(BagError::WrongType {
                    path: path.display().to_string(),
                    topic: topic.into(),
                    found: m.message_type.clone(),
                    expected: expected.clone(),
                });
            }
            // Bag records hold the bare message (decode_slice expects a length prefix).
            T::decode(m.data.as_slice())
                .map(|v| (m.time_ns, v))
                .map_err(|e| BagError::Decode {
                    path: path.display().to_string(),
                    topic: topic.into(),
                    reason: e.to_string(),
                })
        })
        .collect()
}
