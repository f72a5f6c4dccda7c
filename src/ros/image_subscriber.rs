//! A sensor_msgs/Image subscriber of the node's own, for the one topic
//! whose messages are large: each publisher's frames are read by one
//! thread into one reused buffer, parsed in place and answered by that
//! same thread (see [`crate::ros::tcpros`] for why not rosrust's).
//!
//! It lives beside rosrust's node, not instead of it:
//! - it registers with the master under rosrust's slave URI and the node's
//!   name, so `rostopic info` and `rosnode info` show one node (a second
//!   URI for the same caller id would make the master shut the node down);
//! - the master's publisherUpdate calls go to rosrust's slave, which
//!   ignores topics it does not subscribe itself; so this subscriber asks
//!   the master for the topic's publishers again, every [`POLL_PERIOD`]
//!   while it has none and every [`POLL_PERIOD_CONNECTED`] once it has one
//!   (registerSubscriber is idempotent and answers with the current list;
//!   the master is a Python process on the same cores as the servo);
//! - it resolves its topic with the node's namespace and the command
//!   line's remappings as rosrust does its own.

use std::collections::HashMap;
use std::io;
use std::net::{Shutdown, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rosrust::Message;
use rosrust_msg::sensor_msgs::Image;
use xml_rpc::{Url, Value};

use super::tcpros::{self, HeaderError, ImageMessage, MessageError, MessageReader, NameError};

/// How often the master is asked for the topic's publishers while none is
/// connected: a camera driver started after the node is followed within
/// this.
pub const POLL_PERIOD: Duration = Duration::from_millis(250);
/// The same once a publisher is connected (a second camera publisher on
/// the same topic is rare; a lost one drops to [`POLL_PERIOD`] at once).
pub const POLL_PERIOD_CONNECTED: Duration = Duration::from_secs(2);
/// Connecting to a publisher and exchanging headers must end within this
/// (one deadline for the whole exchange, not per read: a publisher that
/// trickles its header a byte at a time is cut off too).
const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);
/// A connection still not open after this (a publisher whose requestTopic
/// never answers: rosrust's XML-RPC client has no timeout) is forgotten, so
/// the next poll can try that publisher again.
const CONNECTING_GIVE_UP: Duration = Duration::from_secs(10);
/// How long dropping the subscriber waits for its threads that are not
/// answering a frame (discovery, connections still connecting) and for
/// the master's unregisterSubscriber.
const JOIN_TIMEOUT: Duration = Duration::from_secs(2);
/// At most this many publishers are read at once (each holds a thread
/// and a frame-sized buffer; a camera topic has one).
pub const MAX_CONNECTIONS: usize = 8;

#[derive(Debug, thiserror::Error)]
pub enum SubscribeError {
    #[error("rosrust is not initialized (the subscriber registers under its node)")]
    NotInitialized,
    #[error("topic name: {0}")]
    Name(#[from] NameError),
    #[error("master at {uri}: {reason}")]
    Master { uri: String, reason: String },
    #[error("publisher {uri}: {reason}")]
    Publisher { uri: String, reason: String },
    #[error("publisher {uri}: {source}")]
    Header {
        uri: String,
        #[source]
        source: HeaderError,
    },
    #[error("publisher {uri}: {source}")]
    Io {
        uri: String,
        #[source]
        source: io::Error,
    },
}

/// What a connection hands the callback: a parsed frame, or why the bytes
/// it received are not one (the node answers that with hover).
pub type Received<'a> = Result<ImageMessage<'a>, MessageError>;

type Callback = dyn Fn(Received<'_>) + Send + Sync;

struct Connection {
    id: u64,
    started: Instant,
    /// A handle on the socket, to wake a blocked read when stopping.
    stream: Option<TcpStream>,
    thread: Option<JoinHandle<()>>,
}

impl Connection {
    /// Its thread runs and it is open, or has been connecting for less
    /// than [`CONNECTING_GIVE_UP`].
    fn alive(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
            && (self.stream.is_some() || self.started.elapsed() < CONNECTING_GIVE_UP)
    }
}

struct Shared {
    stop: AtomicBool,
    /// Held (read) by a connection for each callback, from its check of
    /// `stop` to the callback's end; the drop takes it (write) after
    /// setting `stop`, so that no callback runs once the drop is done.
    answering: RwLock<()>,
    topic: String,
    caller_id: String,
    caller_api: String,
    master: Url,
    callback: Box<Callback>,
    connections: Mutex<HashMap<String, Connection>>,
    next_id: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Subscribed while it lives; dropping it closes the connections, waits
/// for a frame being answered, and unregisters from the master. No
/// callback starts after the drop has begun.
pub struct ImageSubscriber {
    shared: Arc<Shared>,
    discovery: Option<JoinHandle<()>>,
}

impl ImageSubscriber {
    /// Subscribes to `name` (resolved against the node's name and
    /// remappings) on the node that rosrust has started. Fails if the
    /// master cannot be reached or refuses the registration; publishers
    /// that cannot be reached are retried at the next poll.
    pub fn subscribe<F>(name: &str, callback: F) -> Result<Self, SubscribeError>
    where
        F: Fn(Received<'_>) + Send + Sync + 'static,
    {
        if !rosrust::is_initialized() {
            return Err(SubscribeError::NotInitialized);
        }
        let caller_id = rosrust::name();
        let topic = tcpros::resolve_name(name, &caller_id, &rosrust::api::resolve::mappings())?;
        let master_uri = rosrust::api::resolve::master();
        let master = master_uri.parse::<Url>().map_err(|e| SubscribeError::Master {
            uri: master_uri.clone(),
            reason: format!("not a URI: {e}"),
        })?;
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            answering: RwLock::new(()),
            topic,
            caller_id,
            caller_api: rosrust::uri(),
            master,
            callback: Box::new(callback),
            connections: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(1),
        });
        let publishers = register(&shared)?;
        // From here on an error drops the subscriber, which closes what
        // was opened and unregisters.
        let mut subscriber = Self {
            shared,
            discovery: None,
        };
        connect_new(&subscriber.shared, publishers);
        let shared = subscriber.shared.clone();
        let discovery = std::thread::Builder::new()
            .name("image_discovery".into())
            .spawn(move || discover(&shared))
            .map_err(|source| SubscribeError::Io {
                uri: master_uri.clone(),
                source,
            })?;
        subscriber.discovery = Some(discovery);
        Ok(subscriber)
    }

    /// The resolved topic.
    pub fn topic(&self) -> &str {
        &self.shared.topic
    }
}

impl Drop for ImageSubscriber {
    fn drop(&mut self) {
        let s = &self.shared;
        s.stop.store(true, Ordering::SeqCst);
        // No callback starts after this; one in flight is waited for, so
        // that whatever the caller publishes next (hover) comes after it.
        drop(s.answering.write().unwrap_or_else(|p| p.into_inner()));
        let deadline = Instant::now() + JOIN_TIMEOUT;
        let wait_for = |thread: JoinHandle<()>, what: &str| {
            while !thread.is_finished() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(1));
            }
            if thread.is_finished() {
                let _ = thread.join();
            } else {
                // Inside an XML-RPC call that does not answer (no timeout
                // there); it starts no callback, it sees `stop`.
                rosrust::ros_warn!("image subscriber: {what} still busy at shutdown; left behind");
            }
        };
        if let Some(discovery) = self.discovery.take() {
            discovery.thread().unpark();
            wait_for(discovery, "the publisher poll");
        }
        let connections = std::mem::take(&mut *lock(&s.connections));
        for connection in connections.values() {
            if let Some(stream) = &connection.stream {
                let _ = stream.shutdown(Shutdown::Both);
            }
        }
        for (uri, mut connection) in connections {
            if let Some(thread) = connection.thread.take() {
                wait_for(thread, &format!("the connection to {uri}"));
            }
        }
        // The master may not answer (gone, or its host off the network):
        // the call runs on its own thread, waited for up to the deadline.
        let (done, result) = std::sync::mpsc::channel();
        let (master, params) = (
            s.master.clone(),
            vec![
                Value::String(s.caller_id.clone()),
                Value::String(s.topic.clone()),
                Value::String(s.caller_api.clone()),
            ],
        );
        let spawned = std::thread::Builder::new()
            .name("image_unregister".into())
            .spawn(move || {
                let _ = done.send(call(&master, "unregisterSubscriber", params));
            });
        let outcome = match spawned {
            Ok(_) => result
                .recv_timeout(JOIN_TIMEOUT)
                .unwrap_or_else(|_| Err(format!("no answer within {JOIN_TIMEOUT:?}"))),
            Err(e) => Err(format!("no thread: {e}")),
        };
        if let Err(e) = outcome {
            rosrust::ros_warn!("image subscriber: cannot unregister {} from the master: {e}", s.topic);
        }
    }
}

/// An XML-RPC call to a ROS API: `[code, status message, value]` with
/// code 1 for success; returns the value.
fn call(uri: &Url, method: &str, params: Vec<Value>) -> Result<Value, String> {
    let response = xml_rpc::call_value(uri, method, params).map_err(|e| e.to_string())?;
    let mut params = response.map_err(|fault| format!("fault {}: {}", fault.code, fault.message))?;
    // The triple comes as one array parameter; some servers send three.
    let triple = match params.as_mut_slice() {
        [Value::Array(triple)] => std::mem::take(triple),
        _ => params,
    };
    match <[Value; 3]>::try_from(triple) {
        Ok([Value::Int(1), _, value]) => Ok(value),
        Ok([Value::Int(code), Value::String(message), _]) => Err(format!("{method}: code {code}: {message}")),
        _ => Err(format!("{method}: not a [code, message, value] reply")),
    }
}

fn strings(value: Value) -> Vec<String> {
    match value {
        Value::Array(items) => items
            .into_iter()
            .filter_map(|v| match v {
                Value::String(s) => Some(s),
                _ => None,
            })
            .collect(),
        _ => Vec::new(),
    }
}

/// Registers (again) and returns the topic's publishers' slave URIs.
fn register(s: &Shared) -> Result<Vec<String>, SubscribeError> {
    call(
        &s.master,
        "registerSubscriber",
        vec![
            Value::String(s.caller_id.clone()),
            Value::String(s.topic.clone()),
            Value::String(Image::msg_type()),
            Value::String(s.caller_api.clone()),
        ],
    )
    .map(strings)
    .map_err(|reason| SubscribeError::Master {
        uri: s.master.to_string(),
        reason,
    })
}

fn discover(shared: &Arc<Shared>) {
    let mut last_poll = Instant::now();
    while !shared.stop.load(Ordering::SeqCst) {
        let connected = lock(&shared.connections)
            .values()
            .any(|c| c.alive() && c.stream.is_some());
        let period = if connected { POLL_PERIOD_CONNECTED } else { POLL_PERIOD };
        let due = period.saturating_sub(last_poll.elapsed());
        if !due.is_zero() {
            // At most POLL_PERIOD, so that a lost connection shortens the
            // wait; the drop unparks.
            std::thread::park_timeout(due.min(POLL_PERIOD));
            continue;
        }
        last_poll = Instant::now();
        match register(shared) {
            Ok(publishers) => connect_new(shared, publishers),
            Err(e) => {
                rosrust::ros_warn_throttle!(5.0, "image subscriber: {e}");
            }
        }
    }
}

/// Starts a connection to each publisher that has none.
fn connect_new(shared: &Arc<Shared>, publishers: Vec<String>) {
    let mut connections = lock(&shared.connections);
    // A connection whose thread ended without forgetting itself (a
    // callback that panicked unwinds past that), or that has been
    // connecting for too long, is no connection.
    connections.retain(|_, c| c.alive());
    for uri in publishers {
        if connections.contains_key(&uri) || shared.stop.load(Ordering::SeqCst) {
            continue;
        }
        if connections.len() >= MAX_CONNECTIONS {
            rosrust::ros_warn_throttle!(
                10.0,
                "image subscriber: {} publishers of {}; reading only {MAX_CONNECTIONS}",
                connections.len() + 1,
                shared.topic
            );
            break;
        }
        let id = shared.next_id.fetch_add(1, Ordering::SeqCst);
        let thread = {
            let (shared, uri) = (shared.clone(), uri.clone());
            std::thread::Builder::new()
                .name("image_connection".into())
                .spawn(move || run_connection(&shared, &uri, id))
        };
        match thread {
            Ok(thread) => {
                connections.insert(
                    uri,
                    Connection {
                        id,
                        started: Instant::now(),
                        stream: None,
                        thread: Some(thread),
                    },
                );
            }
            Err(e) => {
                rosrust::ros_err_throttle!(5.0, "image subscriber: no thread for {uri}: {e}");
            }
        }
    }
}

fn run_connection(shared: &Arc<Shared>, uri: &str, id: u64) {
    match connect(shared, uri, id) {
        Ok(mut reader) => {
            let ended = receive(shared, &mut reader);
            if !shared.stop.load(Ordering::SeqCst) {
                rosrust::ros_info!(
                    "image subscriber: connection to {uri} ended ({ended}); {} frames were overtaken by newer ones",
                    reader.skipped()
                );
            }
        }
        Err(e) => {
            rosrust::ros_warn_throttle!(5.0, "image subscriber: {e}");
        }
    }
    // Forget this connection so the next poll can open a new one; by id,
    // since a newer connection to the same publisher may exist by now.
    let mut connections = lock(&shared.connections);
    if connections.get(uri).is_some_and(|c| c.id == id) {
        connections.remove(uri);
    }
}

/// requestTopic, the TCP connection and the header exchange.
fn connect(shared: &Shared, uri: &str, id: u64) -> Result<MessageReader, SubscribeError> {
    let publisher_error = |reason: String| SubscribeError::Publisher {
        uri: uri.into(),
        reason,
    };
    let io_error = |source: io::Error| SubscribeError::Io {
        uri: uri.into(),
        source,
    };
    let slave = uri
        .parse::<Url>()
        .map_err(|e| publisher_error(format!("not a URI: {e}")))?;
    let protocols = Value::Array(vec![Value::Array(vec![Value::String("TCPROS".into())])]);
    let reply = call(
        &slave,
        "requestTopic",
        vec![
            Value::String(shared.caller_id.clone()),
            Value::String(shared.topic.clone()),
            protocols,
        ],
    )
    .map_err(publisher_error)?;
    let (host, port) = match reply {
        Value::Array(p) => match p.as_slice() {
            [Value::String(protocol), Value::String(host), Value::Int(port)] if protocol == "TCPROS" => {
                (host.clone(), *port)
            }
            _ => return Err(publisher_error(format!("requestTopic: no TCPROS endpoint in {p:?}"))),
        },
        other => return Err(publisher_error(format!("requestTopic: unexpected reply {other:?}"))),
    };
    let port = u16::try_from(port).map_err(|_| publisher_error(format!("requestTopic: port {port}")))?;
    let address = (host.as_str(), port)
        .to_socket_addrs()
        .map_err(io_error)?
        .next()
        .ok_or_else(|| publisher_error(format!("no address for {host}")))?;
    let deadline = Instant::now() + CONNECT_TIMEOUT;
    let mut stream = TcpStream::connect_timeout(&address, CONNECT_TIMEOUT).map_err(io_error)?;
    stream.set_nodelay(true).map_err(io_error)?;
    // As roscpp does for TCPROS: a publisher whose host vanished (no FIN)
    // ends the connection instead of leaving its thread blocked for good.
    set_keepalive(&stream).map_err(io_error)?;
    stream.set_write_timeout(Some(CONNECT_TIMEOUT)).map_err(io_error)?;
    let (definition, md5sum, msg_type) = (Image::msg_definition(), Image::md5sum(), Image::msg_type());
    tcpros::write_header(
        &mut stream,
        &[
            ("message_definition", &definition),
            ("callerid", &shared.caller_id),
            ("topic", &shared.topic),
            ("md5sum", &md5sum),
            ("type", &msg_type),
            ("tcp_nodelay", "1"),
        ],
    )
    .map_err(io_error)?;
    let header = tcpros::read_header(&mut ByDeadline {
        stream: &stream,
        deadline,
    })
    .map_err(|source| SubscribeError::Header {
        uri: uri.into(),
        source,
    })?;
    if let Some(error) = header.get("error") {
        return Err(publisher_error(format!("refused the connection: {error}")));
    }
    match header.get("md5sum").map(String::as_str) {
        Some(theirs) if theirs == md5sum || theirs == "*" => {}
        theirs => {
            return Err(publisher_error(format!(
                "publishes md5sum {theirs:?}, not sensor_msgs/Image's {md5sum}"
            )))
        }
    }
    stream.set_read_timeout(None).map_err(io_error)?;
    stream.set_write_timeout(None).map_err(io_error)?;
    let handle = stream.try_clone().map_err(io_error)?;
    match lock(&shared.connections).get_mut(uri).filter(|c| c.id == id) {
        Some(connection) => connection.stream = Some(handle),
        // Given up on while connecting (or the subscriber is stopping):
        // a newer connection, if any, reads this publisher.
        None => return Err(publisher_error("connected after it was given up on".into())),
    }
    Ok(MessageReader::new(stream))
}

/// Reads from a stream with one deadline for every read together.
struct ByDeadline<'a> {
    stream: &'a TcpStream,
    deadline: Instant,
}

impl io::Read for ByDeadline<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(io::Error::new(
                io::ErrorKind::TimedOut,
                format!("no connection header within {CONNECT_TIMEOUT:?}"),
            ));
        }
        self.stream.set_read_timeout(Some(left))?;
        (&mut &*self.stream).read(buf)
    }
}

fn set_keepalive(stream: &TcpStream) -> io::Result<()> {
    use std::os::fd::AsRawFd;
    super::nodelay::set_int_option(stream.as_raw_fd(), libc::SOL_SOCKET, libc::SO_KEEPALIVE, 1)
}

/// Answers frames until the connection ends or the subscriber stops;
/// returns why it ended.
fn receive(shared: &Shared, reader: &mut MessageReader) -> String {
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return "stopped".into();
        }
        let bytes = match reader.newest() {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return "closed by the publisher".into(),
            Err(e) => return e.to_string(),
        };
        // The check and the callback under one read guard: the drop sets
        // `stop` and then waits for the write guard.
        let _answering = shared.answering.read().unwrap_or_else(|p| p.into_inner());
        if shared.stop.load(Ordering::SeqCst) {
            return "stopped".into();
        }
        (shared.callback)(ImageMessage::parse(bytes));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_header_trickled_a_byte_at_a_time_is_cut_off_at_the_deadline() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let mut sender = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        let (receiver, _) = listener.accept().unwrap();
        let mut header = Vec::new();
        tcpros::write_header(&mut header, &[("callerid", "/slow_publisher"), ("md5sum", "*")]).unwrap();
        let trickle = std::thread::spawn(move || {
            use std::io::Write;
            for byte in header {
                if sender.write_all(&[byte]).is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        let started = Instant::now();
        let result = tcpros::read_header(&mut ByDeadline {
            stream: &receiver,
            deadline: started + Duration::from_millis(200),
        });
        let took = started.elapsed();
        assert!(
            matches!(&result, Err(HeaderError::Io(e)) if e.kind() == io::ErrorKind::TimedOut
                || e.kind() == io::ErrorKind::WouldBlock),
            "{result:?}"
        );
        // Each byte came well within any per-read timeout; only the
        // deadline over all of them stops it.
        assert!(took < Duration::from_millis(600), "{took:?}");
        drop(receiver);
        let _ = trickle.join();
    }

    #[test]
    fn subscribing_before_rosrust_is_initialized_is_an_error_not_a_panic() {
        let result = ImageSubscriber::subscribe("bebop/image_raw", |_| {});
        assert!(matches!(result, Err(SubscribeError::NotInitialized)));
    }
}
