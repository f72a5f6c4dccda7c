//! TCP_NODELAY on the node's TCP sockets.
//!
//! rosrust never sets TCP_NODELAY, not even when a subscriber asks for it
//! in its connection header (`tcp_nodelay: 1`, which roscpp and rospy
//! honour). A small message (cmd_vel: 52 bytes) written while the previous
//! one is not yet acknowledged then waits in the kernel (Nagle's
//! algorithm) until the receiver's delayed acknowledgement comes, up to
//! 40 ms: in one run of `make latency` of three every command at 30 Hz
//! reached the subscriber 36 ms after its image instead of 2.7. The node
//! sets the option on every TCP socket it holds, new ones included (the
//! subscribers' connections are accepted by rosrust's threads, out of
//! reach), from its main loop. For the images it receives the option
//! changes nothing: they are large and one-way.

use std::io;

/// Sets TCP_NODELAY on every open TCP socket of this process (IPv4 and
/// IPv6 stream sockets; others are left alone). Returns how many sockets
/// now have it. A socket closed meanwhile is skipped.
pub fn set_on_open_sockets() -> io::Result<usize> {
    let mut set = 0;
    for entry in std::fs::read_dir("/proc/self/fd")? {
        let Ok(entry) = entry else { continue };
        let Some(fd) = entry.file_name().to_str().and_then(|n| n.parse::<i32>().ok()) else {
            continue;
        };
        if is_tcp_socket(fd) && set_nodelay(fd) {
            set += 1;
        }
    }
    Ok(set)
}

fn int_option(fd: i32, level: i32, name: i32) -> Option<i32> {
    let mut value: libc::c_int = 0;
    let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
    // SAFETY: `value` and `len` are valid for writes of the sizes given; a
    // descriptor that is not a socket (or was closed) makes the call fail
    // with an error code, nothing else.
    let rc = unsafe { libc::getsockopt(fd, level, name, (&mut value as *mut libc::c_int).cast(), &mut len) };
    (rc == 0).then_some(value)
}

fn is_tcp_socket(fd: i32) -> bool {
    int_option(fd, libc::SOL_SOCKET, libc::SO_TYPE) == Some(libc::SOCK_STREAM)
        && matches!(
            int_option(fd, libc::SOL_SOCKET, libc::SO_DOMAIN),
            Some(libc::AF_INET) | Some(libc::AF_INET6)
        )
}

/// Sets an integer socket option (`setsockopt`); also used for the image
/// subscriber's keepalive.
pub fn set_int_option(fd: i32, level: i32, name: i32, value: i32) -> io::Result<()> {
    let value: libc::c_int = value;
    // SAFETY: `value` is a valid c_int for the duration of the call; the
    // kernel only reads it. A bad descriptor makes the call fail.
    let rc = unsafe {
        libc::setsockopt(
            fd,
            level,
            name,
            (&value as *const libc::c_int).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

fn set_nodelay(fd: i32) -> bool {
    int_option(fd, libc::IPPROTO_TCP, libc::TCP_NODELAY) == Some(1)
        || set_int_option(fd, libc::IPPROTO_TCP, libc::TCP_NODELAY, 1).is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::{TcpListener, TcpStream, UdpSocket};
    use std::os::fd::AsRawFd;

    #[test]
    fn every_tcp_socket_gets_nodelay_and_nothing_else_is_touched() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        let (server, _) = listener.accept().unwrap();
        let udp = UdpSocket::bind("127.0.0.1:0").unwrap();
        assert!(!client.nodelay().unwrap() && !server.nodelay().unwrap());
        let set = set_on_open_sockets().unwrap();
        assert!(set >= 2, "{set} sockets");
        assert!(client.nodelay().unwrap(), "the connecting side");
        assert!(
            server.nodelay().unwrap(),
            "the accepted side (as rosrust's publisher holds it)"
        );
        assert!(!is_tcp_socket(udp.as_raw_fd()));
        assert!(!is_tcp_socket(-1));
    }
}
