//! Opening the MAVLink 2 transport (UDP, TCP, serial) with read timeouts and signing.

use crate::config::{LinkAddress, Signing};
use mavlink::dialects::ardupilotmega as mav;
use mavlink::{Connectable, MavConnection, MavHeader};
use std::io;
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::time::{Duration, Instant};

/// How long one blocking receive waits before the receive thread looks at its stop flag.
pub const RECV_POLL: Duration = Duration::from_millis(100);

/// Why the link could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The address did not resolve or the socket/port could not be opened.
    #[error("opening {address}: {source}")]
    Open {
        /// The address.
        address: String,
        /// The I/O error.
        source: io::Error,
    },
    /// `tcpin:` heard no connection in time.
    #[error("listening on {address}: no connection within {waited:?}")]
    AcceptTimeout {
        /// The address.
        address: String,
        /// How long we waited (wall clock).
        waited: Duration,
    },
}

/// One receive attempt.
// Boxing the message would allocate on every receive; the value lives on the stack briefly.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Recv {
    Message(MavHeader, mav::MavMessage),
    /// Nothing arrived within [`RECV_POLL`].
    Idle,
    /// A frame did not decode (bad CRC, unknown id, rejected signature…).
    Bad,
    /// The transport failed (closed TCP stream, unplugged serial port).
    Closed(String),
}

/// A second handle on the socket, used only to wait until bytes are readable.
enum Waiter {
    Udp(UdpSocket),
    Tcp(TcpStream),
    /// Serial: `try_recv` itself waits one port timeout.
    None,
}

/// An open link with our own header.
///
/// Receiving never uses the connection's blocking `recv`: that call keeps reading for as
/// long as frames arrive that it drops (an unsigned or wrongly signed peer sending at
/// 30 Hz), so it could block forever. Instead a cloned socket handle waits (with a timeout)
/// for readability, and `try_recv` drains what is there without blocking.
pub(crate) struct Link {
    conn: mavlink::Connection<mav::MavMessage>,
    waiter: Waiter,
    header: MavHeader,
}

/// Pause between `tcpout:` attempts while the peer refuses.
const RETRY: Duration = Duration::from_millis(250);

fn open_err(address: &LinkAddress) -> impl Fn(io::Error) -> LinkError + '_ {
    move |source| LinkError::Open { address: address.to_string(), source }
}

fn resolve(a: &str) -> io::Result<SocketAddr> {
    a.to_socket_addrs()?
        .next()
        .ok_or_else(|| io::Error::new(io::ErrorKind::AddrNotAvailable, "address resolved to nothing"))
}

fn tcp_conn(stream: TcpStream) -> io::Result<(mavlink::Connection<mav::MavMessage>, Waiter)> {
    stream.set_nonblocking(false)?;
    stream.set_nodelay(true)?;
    stream.set_read_timeout(Some(RECV_POLL))?;
    let waiter = stream.try_clone()?;
    let conn = mavlink::TcpConfig::from_stream(stream)?.connect::<mav::MavMessage>()?;
    Ok((conn, Waiter::Tcp(waiter)))
}

fn udp_conn(sock: UdpSocket, mode: mavlink::UdpMode) -> io::Result<(mavlink::Connection<mav::MavMessage>, Waiter)> {
    sock.set_read_timeout(Some(RECV_POLL))?;
    let waiter = sock.try_clone()?;
    let conn = mavlink::UdpConfig::from_socket(sock, mode)?.connect::<mav::MavMessage>()?;
    Ok((conn, Waiter::Udp(waiter)))
}

impl Link {
    /// Opens `address`; `accept_timeout` bounds `tcpin:` and `tcpout:` (wall clock: nothing
    /// is running yet).
    pub(crate) fn open(
        address: &LinkAddress,
        signing: Option<&Signing>,
        system_id: u8,
        component_id: u8,
        accept_timeout: Duration,
    ) -> Result<Self, LinkError> {
        let err = open_err(address);
        let (mut conn, waiter) = match address {
            LinkAddress::UdpIn(a) => {
                let sock = UdpSocket::bind(resolve(a).map_err(&err)?).map_err(&err)?;
                udp_conn(sock, mavlink::UdpMode::Udpin).map_err(&err)?
            }
            LinkAddress::UdpOut(a) => {
                let peer = resolve(a).map_err(&err)?;
                let any: SocketAddr = if peer.is_ipv6() { "[::]:0".parse() } else { "0.0.0.0:0".parse() }
                    .map_err(|e| err(io::Error::new(io::ErrorKind::InvalidInput, e)))?;
                let sock = UdpSocket::bind(any).map_err(&err)?;
                sock.connect(peer).map_err(&err)?;
                udp_conn(sock, mavlink::UdpMode::Udpout).map_err(&err)?
            }
            LinkAddress::TcpOut(a) => {
                // A flight controller still booting refuses connections (SITL listens a few
                // seconds after it starts): retry until the connect timeout, then report the
                // last refusal.
                let peer = resolve(a).map_err(&err)?;
                let start = Instant::now();
                let stream = loop {
                    let left = accept_timeout.saturating_sub(start.elapsed()).max(Duration::from_millis(10));
                    match TcpStream::connect_timeout(&peer, left) {
                        Ok(s) => break s,
                        Err(e)
                            if e.kind() == io::ErrorKind::ConnectionRefused
                                && start.elapsed() + RETRY < accept_timeout =>
                        {
                            std::thread::sleep(RETRY);
                        }
                        Err(e) => return Err(err(e)),
                    }
                };
                tcp_conn(stream).map_err(&err)?
            }
            LinkAddress::TcpIn(a) => {
                let listener = TcpListener::bind(resolve(a).map_err(&err)?).map_err(&err)?;
                listener.set_nonblocking(true).map_err(&err)?;
                let start = Instant::now();
                let stream = loop {
                    match listener.accept() {
                        Ok((s, _)) => break s,
                        Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                            if start.elapsed() >= accept_timeout {
                                return Err(LinkError::AcceptTimeout {
                                    address: address.to_string(),
                                    waited: accept_timeout,
                                });
                            }
                            std::thread::sleep(Duration::from_millis(10));
                        }
                        Err(e) => return Err(err(e)),
                    }
                };
                tcp_conn(stream).map_err(&err)?
            }
            LinkAddress::Serial { port, baud } => {
                let conn = mavlink::SerialConfig::new(port.clone(), *baud)
                    .timeout(Duration::from_millis(20))
                    .connect::<mav::MavMessage>()
                    .map_err(&err)?;
                (conn, Waiter::None)
            }
        };
        if let Some(s) = signing {
            // Sign everything we send; accept nothing unsigned.
            conn.setup_signing(Some(mavlink::SigningConfig::new(s.key, s.link_id, true, false)));
        }
        Ok(Link { conn, waiter, header: MavHeader { system_id: system_id.into(), component_id, sequence: 0 } })
    }

    /// Sends one message with our header (the connection numbers the sequence).
    pub(crate) fn send(&self, msg: &mav::MavMessage) -> Result<usize, mavlink::error::MessageWriteError> {
        self.conn.send(&self.header, msg)
    }

    fn try_once(&self) -> Recv {
        match self.conn.try_recv() {
            Ok((h, m)) => Recv::Message(h, m),
            Err(mavlink::error::MessageReadError::Io(e)) => match e.kind() {
                io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted => Recv::Idle,
                // UDP reports ICMP "port unreachable" when the peer is not (yet) listening.
                io::ErrorKind::ConnectionRefused => Recv::Idle,
                _ => Recv::Closed(e.to_string()),
            },
            Err(mavlink::error::MessageReadError::Parse(_)) => Recv::Bad,
        }
    }

    /// Returns the next message, waiting up to about [`RECV_POLL`] when none is buffered.
    pub(crate) fn recv(&self) -> Recv {
        match self.try_once() {
            Recv::Idle => {}
            other => return other,
        }
        let mut probe = [0u8; 1];
        let ready = match &self.waiter {
            Waiter::Udp(s) => s.peek(&mut probe).map(|_| ()),
            Waiter::Tcp(s) => match s.peek(&mut probe) {
                Ok(0) => return Recv::Closed("TCP connection closed by the peer".into()),
                Ok(_) => Ok(()),
                Err(e) => Err(e),
            },
            Waiter::None => Ok(()),
        };
        match ready {
            Ok(()) => self.try_once(),
            Err(e) => match e.kind() {
                io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted => Recv::Idle,
                io::ErrorKind::ConnectionRefused => {
                    // Nobody listening yet (UDP): do not spin.
                    std::thread::sleep(Duration::from_millis(20));
                    Recv::Idle
                }
                _ => Recv::Closed(e.to_string()),
            },
        }
    }
}
