//! The parts of ROS 1's wire protocol that the image subscriber
//! ([`crate::ros::image_subscriber`]) speaks itself: graph names with
//! remapping, the TCPROS connection header, length-prefixed messages read
//! into one reused buffer (the newest complete one only), and a
//! sensor_msgs/Image parsed in place.
//!
//! Why not rosrust's subscriber: it copies each 921,600-byte frame three
//! times (read into a fresh vector, cloned for each local subscriber,
//! copied again into the decoded message) and hands it across two threads
//! before the callback runs; on the node's profile that was a quarter of
//! its CPU. Here the frame is read once, by the thread that then answers
//! it.

use std::collections::HashMap;
use std::io::{self, Read, Write};
use std::net::TcpStream;
use std::os::fd::AsRawFd;

/// A connection header larger than this is refused (real ones are a few
/// kilobytes: the message definition is the longest field).
pub const MAX_HEADER_BYTES: usize = 1 << 20;

/// A message larger than this closes the connection instead of being
/// read: 128 MiB holds an 8K RGB frame, and a corrupted length prefix must
/// not make the node allocate gigabytes. (The buffer grows only as the
/// message's bytes arrive, [`GROWTH_BYTES`] at a time, so a lying prefix
/// alone allocates nothing.)
pub const MAX_MESSAGE_BYTES: usize = 128 << 20;

/// The buffer's growth step while a message is read.
pub const GROWTH_BYTES: usize = 1 << 20;

/// At most this many waiting messages are skipped before one is handed
/// out, so that a flood of small messages cannot keep the reader from
/// returning (and from seeing that the subscriber stops).
pub const MAX_SKIPS: u64 = 64;

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum NameError {
    #[error("empty graph name")]
    Empty,
    #[error("graph name {0:?} has a character ROS does not allow")]
    BadCharacter(String),
    #[error("node name {0:?} is not a global name")]
    NodeNotGlobal(String),
}

/// Checks the characters of a graph name (letters, digits, `_`, `/`, and
/// a leading `~`); empty segments (`a//b`) are squeezed later.
fn check_name(name: &str) -> Result<(), NameError> {
    if name.is_empty() {
        return Err(NameError::Empty);
    }
    let body = name.strip_prefix('~').unwrap_or(name);
    if body.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/') {
        Ok(())
    } else {
        Err(NameError::BadCharacter(name.into()))
    }
}

/// Joins segments with single slashes, global (`/a/b`), no trailing slash.
fn squeeze(path: &str) -> String {
    let segments: Vec<&str> = path.split('/').filter(|s| !s.is_empty()).collect();
    format!("/{}", segments.join("/"))
}

/// A name resolved against the node's name, as roscpp does: global names
/// stay, private names (`~x`) go under the node, relative ones under the
/// node's namespace.
fn resolve_plain(name: &str, node: &str) -> Result<String, NameError> {
    check_name(name)?;
    if !node.starts_with('/') {
        return Err(NameError::NodeNotGlobal(node.into()));
    }
    let node = squeeze(node);
    Ok(if name.starts_with('/') {
        squeeze(name)
    } else if let Some(private) = name.strip_prefix('~') {
        squeeze(&format!("{node}/{private}"))
    } else {
        let namespace = node.rsplit_once('/').map_or("", |(ns, _)| ns);
        squeeze(&format!("{namespace}/{name}"))
    })
}

/// The topic a node named `node` (global, e.g. `/uav1/ibvs_node`) reaches
/// under `name`, after the command line's remappings (`from:=to`, both
/// sides resolved the same way). Of two remappings of the same name the
/// last wins, as in roscpp (`remappings[from] = to` in order) and rosrust:
/// roslaunch passes a group's `<remap>` before the node's own. rosrust
/// resolves its own topics like this but keeps the resolver private, so
/// the image subscriber resolves its one topic here.
pub fn resolve_name(name: &str, node: &str, remaps: &[(String, String)]) -> Result<String, NameError> {
    let resolved = resolve_plain(name, node)?;
    for (from, to) in remaps.iter().rev() {
        // A remapping that is not a valid name cannot match a valid one.
        if resolve_plain(from, node).ok().as_deref() == Some(resolved.as_str()) {
            return resolve_plain(to, node);
        }
    }
    Ok(resolved)
}

#[derive(Debug, thiserror::Error)]
pub enum HeaderError {
    #[error("connection header: {0}")]
    Io(#[from] io::Error),
    #[error("connection header of {0} bytes (at most {MAX_HEADER_BYTES})")]
    TooLong(usize),
    #[error("connection header: a field runs past the header's end")]
    Truncated,
    #[error("connection header: field {0:?} has no '='")]
    NoEquals(String),
    #[error("connection header: a field is not UTF-8")]
    NotUtf8,
}

/// Writes a connection header: its length, then each `key=value` field
/// with its own length (all little-endian u32).
pub fn write_header<W: Write>(out: &mut W, fields: &[(&str, &str)]) -> io::Result<()> {
    let mut bytes = Vec::new();
    for (key, value) in fields {
        let field = format!("{key}={value}");
        bytes.extend_from_slice(&(field.len() as u32).to_le_bytes());
        bytes.extend_from_slice(field.as_bytes());
    }
    let mut whole = (bytes.len() as u32).to_le_bytes().to_vec();
    whole.extend_from_slice(&bytes);
    out.write_all(&whole)
}

/// Reads a connection header into its fields.
pub fn read_header<R: Read>(input: &mut R) -> Result<HashMap<String, String>, HeaderError> {
    let mut length = [0u8; 4];
    input.read_exact(&mut length)?;
    let length = u32::from_le_bytes(length) as usize;
    if length > MAX_HEADER_BYTES {
        return Err(HeaderError::TooLong(length));
    }
    let mut bytes = vec![0u8; length];
    input.read_exact(&mut bytes)?;
    parse_header_fields(&bytes)
}

fn parse_header_fields(mut bytes: &[u8]) -> Result<HashMap<String, String>, HeaderError> {
    let mut fields = HashMap::new();
    while !bytes.is_empty() {
        let Some((length, rest)) = bytes.split_first_chunk::<4>() else {
            return Err(HeaderError::Truncated);
        };
        let length = u32::from_le_bytes(*length) as usize;
        if length > rest.len() {
            return Err(HeaderError::Truncated);
        }
        let (field, rest) = rest.split_at(length);
        let field = std::str::from_utf8(field).map_err(|_| HeaderError::NotUtf8)?;
        let (key, value) = field
            .split_once('=')
            .ok_or_else(|| HeaderError::NoEquals(field.chars().take(40).collect()))?;
        fields.insert(key.to_owned(), value.to_owned());
        bytes = rest;
    }
    Ok(fields)
}

/// Reads length-prefixed messages from a stream into one buffer that is
/// reused (grown, never shrunk), and skips to the newest complete message
/// when several are waiting: a frame that was overtaken is not worth
/// answering (rosrust's queue of one did the same).
pub struct MessageReader {
    stream: TcpStream,
    buffer: Vec<u8>,
    skipped: u64,
}

impl MessageReader {
    pub fn new(stream: TcpStream) -> Self {
        Self {
            stream,
            buffer: Vec::new(),
            skipped: 0,
        }
    }

    /// Messages read but overtaken by a newer one before they were handed
    /// out, since the start.
    pub fn skipped(&self) -> u64 {
        self.skipped
    }

    fn read_one(&mut self) -> io::Result<usize> {
        let mut length = [0u8; 4];
        self.stream.read_exact(&mut length)?;
        let length = u32::from_le_bytes(length) as usize;
        if length > MAX_MESSAGE_BYTES {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("a message of {length} bytes (at most {MAX_MESSAGE_BYTES}): closing the connection"),
            ));
        }
        let mut filled = 0;
        while filled < length {
            let upto = length.min(filled + GROWTH_BYTES);
            if self.buffer.len() < upto {
                self.buffer.resize(upto, 0);
            }
            self.stream.read_exact(&mut self.buffer[filled..upto])?;
            filled = upto;
        }
        Ok(length)
    }

    /// Whether all of the next message has already arrived.
    fn next_is_complete(&self) -> bool {
        let Some(waiting) = bytes_waiting(&self.stream).filter(|w| *w >= 4) else {
            return false;
        };
        let mut length = [0u8; 4];
        matches!(self.stream.peek(&mut length), Ok(4)) && waiting >= 4 + u32::from_le_bytes(length) as usize
    }

    /// Blocks for the next message, then returns the newest complete one
    /// (its body, without the length prefix), skipping at most
    /// [`MAX_SKIPS`]. A message counts as complete when the socket holds
    /// all of it: with frames larger than the socket's receive buffer
    /// (Linux grows it up to `net.ipv4.tcp_rmem`'s maximum, 6 MiB by
    /// default) none is ever skipped and they are handed out in order.
    pub fn newest(&mut self) -> io::Result<&[u8]> {
        let mut length = self.read_one()?;
        let mut skips = 0;
        while skips < MAX_SKIPS && self.next_is_complete() {
            length = self.read_one()?;
            self.skipped += 1;
            skips += 1;
        }
        Ok(&self.buffer[..length])
    }
}

/// Bytes readable on the socket now (FIONREAD); `None` if the call fails.
fn bytes_waiting(stream: &TcpStream) -> Option<usize> {
    let mut waiting: libc::c_int = 0;
    // SAFETY: FIONREAD writes one c_int through the pointer, which is
    // valid for that write; a bad descriptor only makes the call fail.
    let rc = unsafe { libc::ioctl(stream.as_raw_fd(), libc::FIONREAD, &mut waiting as *mut libc::c_int) };
    (rc == 0 && waiting >= 0).then_some(waiting as usize)
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum MessageError {
    #[error("sensor_msgs/Image: {field} runs past the message's end ({len} bytes)")]
    Truncated { field: &'static str, len: usize },
    #[error("sensor_msgs/Image: {0} is not UTF-8")]
    NotUtf8(&'static str),
    #[error("sensor_msgs/Image: {0} bytes after the last field")]
    TrailingBytes(usize),
}

/// A sensor_msgs/Image borrowed from the received bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageMessage<'a> {
    pub seq: u32,
    pub stamp_sec: u32,
    pub stamp_nsec: u32,
    pub frame_id: &'a str,
    pub height: u32,
    pub width: u32,
    pub encoding: &'a str,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: &'a [u8],
}

struct Fields<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], MessageError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else {
            return Err(MessageError::Truncated {
                field,
                len: self.bytes.len(),
            });
        };
        let taken = &self.bytes[self.at..end];
        self.at = end;
        Ok(taken)
    }

    fn u32(&mut self, field: &'static str) -> Result<u32, MessageError> {
        let b = self.take(4, field)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn bytes(&mut self, field: &'static str) -> Result<&'a [u8], MessageError> {
        let n = self.u32(field)? as usize;
        self.take(n, field)
    }

    fn string(&mut self, field: &'static str) -> Result<&'a str, MessageError> {
        std::str::from_utf8(self.bytes(field)?).map_err(|_| MessageError::NotUtf8(field))
    }
}

impl<'a> ImageMessage<'a> {
    /// Parses a serialized sensor_msgs/Image (the message body, without
    /// the length prefix). Only the layout is checked here; whether the
    /// sizes, step and encoding make an image is the servo's to judge.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, MessageError> {
        let mut f = Fields { bytes, at: 0 };
        let message = ImageMessage {
            seq: f.u32("header.seq")?,
            stamp_sec: f.u32("header.stamp")?,
            stamp_nsec: f.u32("header.stamp")?,
            frame_id: f.string("header.frame_id")?,
            height: f.u32("height")?,
            width: f.u32("width")?,
            encoding: f.string("encoding")?,
            is_bigendian: f.take(1, "is_bigendian")?[0],
            step: f.u32("step")?,
            data: f.bytes("data")?,
        };
        match bytes.len() - f.at {
            0 => Ok(message),
            extra => Err(MessageError::TrailingBytes(extra)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rosrust::RosMsg;
    use rosrust_msg::sensor_msgs::Image;
    use std::net::TcpListener;

    fn names(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect()
    }

    #[test]
    fn names_resolve_like_roscpp() {
        let none = names(&[]);
        assert_eq!(
            resolve_name("bebop/image_raw", "/ibvs_node", &none).unwrap(),
            "/bebop/image_raw"
        );
        assert_eq!(
            resolve_name("bebop/image_raw", "/uav1/ibvs_node", &none).unwrap(),
            "/uav1/bebop/image_raw"
        );
        assert_eq!(
            resolve_name("/cam/image", "/uav1/ibvs_node", &none).unwrap(),
            "/cam/image"
        );
        assert_eq!(
            resolve_name("~image", "/uav1/ibvs_node", &none).unwrap(),
            "/uav1/ibvs_node/image"
        );
        // rosrust builds "/ns//name" from __ns:=/ns/; the empty segment is squeezed.
        assert_eq!(resolve_name("a/b/", "/ns//node", &none).unwrap(), "/ns/a/b");
        assert_eq!(resolve_name("", "/n", &none), Err(NameError::Empty));
        assert!(matches!(
            resolve_name("a b", "/n", &none),
            Err(NameError::BadCharacter(_))
        ));
        assert!(matches!(
            resolve_name("a", "n", &none),
            Err(NameError::NodeNotGlobal(_))
        ));
    }

    #[test]
    fn remaps_match_the_resolved_name_on_both_sides() {
        let node = "/uav1/ibvs_node";
        // The launch file's form: a relative source, a global target.
        let remaps = names(&[("bebop/image_raw", "/bebop2/image_raw")]);
        assert_eq!(
            resolve_name("bebop/image_raw", node, &remaps).unwrap(),
            "/bebop2/image_raw"
        );
        // A global source that names the same topic matches too; a
        // relative target goes under the namespace.
        let remaps = names(&[("/uav1/bebop/image_raw", "camera/image")]);
        assert_eq!(
            resolve_name("bebop/image_raw", node, &remaps).unwrap(),
            "/uav1/camera/image"
        );
        // A source in another namespace does not match; nor a prefix.
        let remaps = names(&[("/bebop/image_raw", "/x"), ("bebop", "/y"), ("bad name", "/z")]);
        assert_eq!(
            resolve_name("bebop/image_raw", node, &remaps).unwrap(),
            "/uav1/bebop/image_raw"
        );
        // Two remappings of the same topic: the last wins, as in roscpp
        // (roslaunch passes the group's before the node's own), also when
        // one names it relative and the other global.
        let remaps = names(&[("bebop/image_raw", "/group"), ("/uav1/bebop/image_raw", "/node")]);
        assert_eq!(resolve_name("bebop/image_raw", node, &remaps).unwrap(), "/node");
        // roslaunch's own form of the namespace: `__ns:=/uav1/`.
        assert_eq!(
            resolve_name("bebop/image_raw", "/uav1//ibvs_node", &names(&[])).unwrap(),
            "/uav1/bebop/image_raw"
        );
    }

    #[test]
    fn a_header_written_is_read_back_and_a_broken_one_is_refused() {
        let mut bytes = Vec::new();
        let fields = [("callerid", "/n"), ("topic", "/a/b"), ("md5sum", "*"), ("eq", "x=y")];
        write_header(&mut bytes, &fields).unwrap();
        let read = read_header(&mut bytes.as_slice()).unwrap();
        assert_eq!(read.len(), 4);
        for (k, v) in fields {
            assert_eq!(read[k], v, "{k}");
        }
        // Every cut short of the whole header is an error, never a panic.
        for cut in 0..bytes.len() {
            assert!(read_header(&mut &bytes[..cut]).is_err(), "cut at {cut}");
        }
        // A field whose length runs past the header's end.
        let mut lying = bytes.clone();
        lying[4] = 200;
        assert!(matches!(
            read_header(&mut lying.as_slice()),
            Err(HeaderError::Truncated)
        ));
        let huge = ((MAX_HEADER_BYTES + 1) as u32).to_le_bytes();
        assert!(matches!(read_header(&mut &huge[..]), Err(HeaderError::TooLong(_))));
        let mut no_equals = Vec::new();
        no_equals.extend_from_slice(&7u32.to_le_bytes());
        no_equals.extend_from_slice(&3u32.to_le_bytes());
        no_equals.extend_from_slice(b"abc");
        assert!(matches!(
            read_header(&mut no_equals.as_slice()),
            Err(HeaderError::NoEquals(_))
        ));
    }

    fn image(width: u32, height: u32, encoding: &str) -> Image {
        let mut msg = Image {
            height,
            width,
            encoding: encoding.into(),
            is_bigendian: 1,
            step: width * 3,
            data: (0..width * height * 3).map(|i| (i * 7 % 251) as u8).collect(),
            ..Default::default()
        };
        msg.header.seq = 77;
        msg.header.stamp = rosrust::Time {
            sec: 1_700_000_000,
            nsec: 123_456_789,
        };
        msg.header.frame_id = "camera_optical".into();
        msg
    }

    /// rosrust's serialization, without its length prefix (the body
    /// [`MessageReader`] hands out).
    fn body(msg: &Image) -> Vec<u8> {
        let framed = msg.encode_vec().unwrap();
        let length = u32::from_le_bytes(framed[..4].try_into().unwrap()) as usize;
        assert_eq!(length, framed.len() - 4);
        framed[4..].to_vec()
    }

    /// rosrust's own serialization is the reference: the parse must give
    /// back every field it wrote.
    #[test]
    fn an_image_serialized_by_rosrust_parses_to_the_same_fields() {
        let msg = image(5, 3, "rgb8");
        let bytes = body(&msg);
        let parsed = ImageMessage::parse(&bytes).unwrap();
        assert_eq!(parsed.seq, 77);
        assert_eq!((parsed.stamp_sec, parsed.stamp_nsec), (1_700_000_000, 123_456_789));
        assert_eq!(parsed.frame_id, "camera_optical");
        assert_eq!((parsed.width, parsed.height, parsed.step), (5, 3, 15));
        assert_eq!(parsed.encoding, "rgb8");
        assert_eq!(parsed.is_bigendian, 1);
        assert_eq!(parsed.data, &msg.data[..]);
    }

    proptest! {
        /// Any cut or extra byte of a real message is an error; a corrupted
        /// byte gives what rosrust's own decoder gives (the same fields, or
        /// an error where it fails), never a panic.
        #[test]
        fn a_damaged_image_message_is_an_error_never_a_panic(
            cut in 0usize..200, flip_at in 0usize..200, flip in any::<u8>(), extra in 1usize..4
        ) {
            let bytes = body(&image(4, 4, "bgr8"));
            let cut = cut.min(bytes.len() - 1);
            let is_truncated = matches!(ImageMessage::parse(&bytes[..cut]), Err(MessageError::Truncated { .. }));
            prop_assert!(is_truncated);
            let mut longer = bytes.clone();
            longer.extend(std::iter::repeat(0).take(extra));
            prop_assert_eq!(ImageMessage::parse(&longer), Err(MessageError::TrailingBytes(extra)));
            let mut corrupted = bytes.clone();
            let at = flip_at % corrupted.len();
            corrupted[at] ^= flip;
            // rosrust's decoder reserves a vector's whole claimed length
            // before reading it: it is only asked where every length lies
            // inside the bytes (our parse got past them, in the same order).
            let reference = || Image::decode(std::io::Cursor::new(&corrupted));
            match ImageMessage::parse(&corrupted) {
                Ok(parsed) => {
                    let Ok(r) = reference() else {
                        return Err(TestCaseError::fail("parsed what rosrust cannot decode"));
                    };
                    prop_assert_eq!(parsed.seq, r.header.seq);
                    prop_assert_eq!((parsed.stamp_sec, parsed.stamp_nsec), (r.header.stamp.sec, r.header.stamp.nsec));
                    prop_assert_eq!(parsed.frame_id, r.header.frame_id.as_str());
                    prop_assert_eq!((parsed.height, parsed.width, parsed.step), (r.height, r.width, r.step));
                    prop_assert_eq!(parsed.encoding, r.encoding.as_str());
                    prop_assert_eq!(parsed.is_bigendian, r.is_bigendian);
                    prop_assert_eq!(parsed.data, &r.data[..]);
                }
                // rosrust ignores bytes after the last field (a length
                // made shorter by the flip leaves some); a field running
                // past the end fails its read there too.
                Err(MessageError::TrailingBytes(_) | MessageError::Truncated { .. }) => {}
                Err(MessageError::NotUtf8(_)) => prop_assert!(reference().is_err(), "refused what rosrust decodes"),
            }
        }
    }

    fn framed(body: &[u8]) -> Vec<u8> {
        let mut out = (body.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(body);
        out
    }

    fn connected_pair() -> (TcpStream, TcpStream) {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let sender = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        let (receiver, _) = listener.accept().unwrap();
        (sender, receiver)
    }

    #[test]
    fn the_reader_hands_out_the_newest_complete_message_and_counts_the_rest() {
        let (mut sender, receiver) = connected_pair();
        let mut reader = MessageReader::new(receiver);
        sender.write_all(&framed(b"first")).unwrap();
        assert_eq!(reader.newest().unwrap(), b"first");
        // Three complete messages waiting and the start of a fourth: the
        // third is handed out, the fourth is not waited for.
        let mut burst = Vec::new();
        for body in [&b"second"[..], b"third, longer than the others", b"fourth"] {
            burst.extend(framed(body));
        }
        let fifth = framed(b"fifth, still on its way");
        burst.extend_from_slice(&fifth[..6]);
        sender.write_all(&burst).unwrap();
        // Let the whole burst arrive before reading.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while bytes_waiting(&reader.stream).unwrap_or(0) < burst.len() && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        assert_eq!(reader.newest().unwrap(), b"fourth");
        assert_eq!(reader.skipped(), 2);
        sender.write_all(&fifth[6..]).unwrap();
        assert_eq!(reader.newest().unwrap(), b"fifth, still on its way");
        // A length prefix beyond the limit closes the reader with an error.
        sender
            .write_all(&((MAX_MESSAGE_BYTES + 1) as u32).to_le_bytes())
            .unwrap();
        assert_eq!(reader.newest().unwrap_err().kind(), io::ErrorKind::InvalidData);
        // A closed stream is an error too (end of file).
        drop(sender);
        assert!(reader.newest().is_err());
    }

    #[test]
    fn a_lying_length_allocates_only_what_arrives_and_a_flood_is_skipped_in_bounded_steps() {
        let (mut sender, receiver) = connected_pair();
        let mut reader = MessageReader::new(receiver);
        // 100 MiB claimed, 10 bytes sent, then the publisher leaves.
        sender.write_all(&(100u32 << 20).to_le_bytes()).unwrap();
        sender.write_all(&[7; 10]).unwrap();
        drop(sender);
        assert!(reader.newest().is_err());
        assert!(
            reader.buffer.len() <= GROWTH_BYTES,
            "{} bytes allocated",
            reader.buffer.len()
        );
        // A burst of 200 small messages: at most MAX_SKIPS are skipped per
        // message handed out.
        let (mut sender, receiver) = connected_pair();
        let mut reader = MessageReader::new(receiver);
        let burst: Vec<u8> = (0..200u32).flat_map(|i| framed(&i.to_le_bytes())).collect();
        sender.write_all(&burst).unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while bytes_waiting(&reader.stream).unwrap_or(0) < burst.len() && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let first = u32::from_le_bytes(reader.newest().unwrap().try_into().unwrap());
        assert_eq!(first as u64, MAX_SKIPS);
        let second = u32::from_le_bytes(reader.newest().unwrap().try_into().unwrap());
        assert_eq!(second as u64, 2 * MAX_SKIPS + 1);
    }
}
