//! Both names of the Foxglove WebSocket protocol on one port.
//!
//! The protocol was `foxglove.websocket.v1`; the foxglove SDK (the `foxglove` crate) renamed it
//! `foxglove.sdk.v1` and accepts only the new names, although the messages are the same
//! (foxglove/ros-foxglove-bridge#382, lichtblick-suite/lichtblick#819). Lichtblick, older Foxglove
//! versions and foxglove_bridge-era clients still offer only the old name and would get an HTTP
//! 400. So the viewer listens here and hands each connection to the crate's server on a loopback
//! port: it renames the offered subprotocol in the client's upgrade request, renames it back in
//! the server's answer. A client that offers the new name passes unchanged.
//!
//! After the handshake it is each client's outbox: it reads the server's messages as soon as they
//! come (whole WebSocket messages, frames unchanged) into a queue of `backlog` messages per client
//! and writes them to the client as fast as the client reads. A client that reads too slowly
//! loses the oldest data messages (`MessageData`; advertisements and other control messages are
//! never dropped), and every one is counted ([`dropped`], the viewer's heartbeat). The crate's own
//! per-client queue then never fills.

use anyhow::{Context, Result};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// Messages dropped for clients that read too slowly, since the viewer started.
static DROPPED: AtomicU64 = AtomicU64::new(0);

/// Messages dropped for slow clients so far.
pub fn dropped() -> u64 {
    DROPPED.load(Ordering::Relaxed)
}

/// A frame larger than this is not one of the viewer's (its messages are a few hundred bytes).
const MAX_FRAME: usize = 16 * 1024 * 1024;

/// The old name, and the one the crate accepts.
pub const LEGACY: &str = "foxglove.websocket.v1";
pub const CURRENT: &str = "foxglove.sdk.v1";

/// An HTTP upgrade request or answer is a few hundred bytes; more is not a WebSocket client.
const MAX_HEAD: usize = 16 * 1024;
/// Connections served at once (two threads each); more are closed at once.
const MAX_CONNECTIONS: usize = 32;
/// Of them, from one address: one peer holding idle sockets cannot lock every viewer out
/// (on loopback every local client shares one address, so a local process still can).
const MAX_PER_PEER: usize = 8;
/// A connection that has not sent its whole upgrade request by then is closed.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(3);

/// Listens on `public` and forwards every connection to the server at `inner`, with an outbox of
/// `backlog` messages per client. Returns the address bound (port 0 picks one); the accepting
/// thread runs until the process exits.
pub fn serve(public: &str, inner: SocketAddr, backlog: usize) -> Result<SocketAddr> {
    let listener =
        TcpListener::bind(public).with_context(|| format!("cannot listen on {public}"))?;
    let bound = listener.local_addr()?;
    let open: std::sync::Arc<Mutex<std::collections::HashMap<std::net::IpAddr, usize>>> =
        Default::default();
    std::thread::Builder::new()
        .name("live-accept".into())
        .spawn(move || {
            for client in listener.incoming().flatten() {
                let Ok(peer) = client.peer_addr() else {
                    continue;
                };
                {
                    let mut open = open.lock().unwrap_or_else(|p| p.into_inner());
                    let total: usize = open.values().sum();
                    let mine = open.get(&peer.ip()).copied().unwrap_or(0);
                    if total >= MAX_CONNECTIONS || mine >= MAX_PER_PEER {
                        tracing::warn!(
                            "live view: refused {peer}: {total} connections open, {mine} from \
                             its address (at most {MAX_CONNECTIONS}, {MAX_PER_PEER} per address)"
                        );
                        continue;
                    }
                    *open.entry(peer.ip()).or_default() += 1;
                }
                let counts = open.clone();
                let spawned =
                    std::thread::Builder::new()
                        .name("live-conn".into())
                        .spawn(move || {
                            match forward(client, inner, backlog) {
                                Ok(()) => tracing::info!("live view client {peer} left"),
                                Err(e) => tracing::info!("live view client {peer} left: {e:#}"),
                            }
                            let mut counts = counts.lock().unwrap_or_else(|p| p.into_inner());
                            if let Some(n) = counts.get_mut(&peer.ip()) {
                                *n -= 1;
                                if *n == 0 {
                                    counts.remove(&peer.ip());
                                }
                            }
                        });
                if spawned.is_err() {
                    tracing::warn!("live view: cannot start a connection's thread");
                    let mut open = open.lock().unwrap_or_else(|p| p.into_inner());
                    if let Some(n) = open.get_mut(&peer.ip()) {
                        *n -= 1;
                    }
                }
            }
        })?;
    Ok(bound)
}

/// Reads an HTTP head (up to the blank line); returns it and any bytes read past it.
fn read_head(s: &mut TcpStream) -> Result<(Vec<u8>, Vec<u8>)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Ok((buf, rest));
        }
        anyhow::ensure!(buf.len() <= MAX_HEAD, "HTTP head over {MAX_HEAD} bytes");
        let n = s.read(&mut chunk)?;
        anyhow::ensure!(n > 0, "connection closed during the handshake");
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// The head with `from` renamed `to` in its Sec-WebSocket-Protocol header(s); and whether it was.
pub fn rename_subprotocol(head: &str, from: &str, to: &str) -> (String, bool) {
    let mut renamed = false;
    let lines: Vec<String> = head
        .split("\r\n")
        .map(|line| match line.split_once(':') {
            Some((name, value)) if name.trim().eq_ignore_ascii_case("sec-websocket-protocol") => {
                let offered: Vec<&str> = value.split(',').map(str::trim).collect();
                if offered.contains(&from) && !offered.contains(&to) {
                    renamed = true;
                    let values: Vec<&str> = offered
                        .iter()
                        .map(|v| if *v == from { to } else { v })
                        .collect();
                    format!("{name}: {}", values.join(", "))
                } else {
                    line.to_string()
                }
            }
            _ => line.to_string(),
        })
        .collect();
    (lines.join("\r\n"), renamed)
}

/// One whole WebSocket message as it came (its frames' bytes), and whether it may be dropped.
#[derive(Debug, PartialEq)]
struct Message {
    bytes: Vec<u8>,
    droppable: bool,
}

/// Splits a stream of server → client frames (unmasked) into whole messages.
struct Messages {
    buf: Vec<u8>,
    /// Frames of a fragmented message so far, and whether its first one was droppable.
    partial: Option<Message>,
}

impl Messages {
    fn new(start: Vec<u8>) -> Messages {
        Messages {
            buf: start,
            partial: None,
        }
    }

    /// The length of the frame at the start of `buf`, once all of it is there.
    fn frame_len(buf: &[u8]) -> std::io::Result<Option<usize>> {
        let &[_, b1, ..] = buf else {
            return Ok(None);
        };
        let masked = b1 & 0x80 != 0;
        let (ext, len) = match b1 & 0x7F {
            126 => match buf.get(2..4) {
                Some(b) => (2, u16::from_be_bytes([b[0], b[1]]) as usize),
                None => return Ok(None),
            },
            127 => match buf.get(2..10) {
                Some(b) => (
                    8,
                    u64::from_be_bytes(b.try_into().expect("8 bytes")) as usize,
                ),
                None => return Ok(None),
            },
            n => (0, n as usize),
        };
        if len > MAX_FRAME {
            return Err(std::io::Error::other(format!("a {len}-byte frame")));
        }
        let total = 2 + ext + if masked { 4 } else { 0 } + len;
        Ok((buf.len() >= total).then_some(total))
    }

    /// The next whole message in what was read so far.
    fn next(&mut self) -> std::io::Result<Option<Message>> {
        while let Some(n) = Self::frame_len(&self.buf)? {
            let frame: Vec<u8> = self.buf.drain(..n).collect();
            let (fin, opcode) = (frame[0] & 0x80 != 0, frame[0] & 0x0F);
            if opcode >= 8 {
                // A control frame (close, ping, pong) may come between fragments: on its own.
                return Ok(Some(Message {
                    bytes: frame,
                    droppable: false,
                }));
            }
            let m = self.partial.get_or_insert_with(|| {
                // Binary, unmasked, first payload byte 1: the protocol's MessageData.
                let header = 2 + match frame[1] & 0x7F {
                    126 => 2,
                    127 => 8,
                    _ => 0,
                };
                Message {
                    bytes: Vec::new(),
                    droppable: opcode == 2 && frame[1] & 0x80 == 0 && frame.get(header) == Some(&1),
                }
            });
            m.bytes.extend_from_slice(&frame);
            if fin {
                return Ok(self.partial.take());
            }
        }
        Ok(None)
    }
}

/// A client's queue of messages to send.
struct Outbox {
    state: Mutex<(VecDeque<Message>, bool)>,
    ready: Condvar,
    capacity: usize,
}

impl Outbox {
    /// Queues `m`; a full queue drops its oldest droppable message (or `m`, if none is older).
    /// Returns how many were dropped.
    fn push(&self, m: Message) -> u64 {
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let mut dropped = 0;
        if st.0.len() >= self.capacity {
            match st.0.iter().position(|q| q.droppable) {
                Some(i) => {
                    st.0.remove(i);
                    dropped += 1;
                }
                None if m.droppable => return 1,
                // Only control messages queued: they are few and never dropped.
                None => {}
            }
        }
        st.0.push_back(m);
        self.ready.notify_one();
        dropped
    }

    fn close(&self) {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).1 = true;
        self.ready.notify_all();
    }

    /// The next message, waiting for one; None once closed and empty.
    fn pop(&self) -> Option<Message> {
        let mut st = self.state.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(m) = st.0.pop_front() {
                return Some(m);
            }
            if st.1 {
                return None;
            }
            st = self.ready.wait(st).unwrap_or_else(|p| p.into_inner());
        }
    }
}

fn forward(mut client: TcpStream, inner: SocketAddr, backlog: usize) -> Result<()> {
    let peer = client.peer_addr()?;
    client.set_read_timeout(Some(HANDSHAKE_TIMEOUT))?;
    let (head, rest) = read_head(&mut client)?;
    let head = String::from_utf8_lossy(&head).into_owned();
    let (head, legacy) = rename_subprotocol(&head, LEGACY, CURRENT);
    let mut server = TcpStream::connect(inner)?;
    server.set_nodelay(true)?;
    client.set_nodelay(true)?;
    server.write_all(head.as_bytes())?;
    server.write_all(&rest)?;
    server.set_read_timeout(Some(Duration::from_secs(10)))?;
    let (answer, rest) = read_head(&mut server)?;
    let answer = String::from_utf8_lossy(&answer).into_owned();
    let answer = if legacy {
        rename_subprotocol(&answer, CURRENT, LEGACY).0
    } else {
        answer
    };
    client.write_all(answer.as_bytes())?;
    client.set_read_timeout(None)?;
    server.set_read_timeout(None)?;
    // Client → server (subscriptions): copied as they come.
    let (mut c2, mut s2) = (client.try_clone()?, server.try_clone()?);
    let up = std::thread::Builder::new()
        .name("live-up".into())
        .spawn(move || {
            let _ = std::io::copy(&mut c2, &mut s2);
            let _ = s2.shutdown(Shutdown::Both);
        })?;
    // Server → outbox: read as soon as it comes, so the server never waits for this client.
    let outbox = std::sync::Arc::new(Outbox {
        state: Mutex::new((VecDeque::new(), false)),
        ready: Condvar::new(),
        capacity: backlog.max(1),
    });
    let reader_box = outbox.clone();
    let mut s3 = server.try_clone()?;
    let reader = std::thread::Builder::new()
        .name("live-read".into())
        .spawn(move || -> u64 {
            let mut messages = Messages::new(rest);
            let mut chunk = vec![0u8; 64 * 1024];
            let mut dropped = 0;
            'read: loop {
                loop {
                    match messages.next() {
                        Ok(Some(m)) => {
                            let n = reader_box.push(m);
                            dropped += n;
                            DROPPED.fetch_add(n, Ordering::Relaxed);
                        }
                        Ok(None) => break,
                        Err(_) => break 'read,
                    }
                }
                match s3.read(&mut chunk) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => messages.buf.extend_from_slice(&chunk[..n]),
                }
            }
            reader_box.close();
            dropped
        })?;
    // Outbox → client, as fast as it reads.
    while let Some(m) = outbox.pop() {
        if client.write_all(&m.bytes).is_err() {
            break;
        }
    }
    let _ = client.shutdown(Shutdown::Both);
    let _ = server.shutdown(Shutdown::Both);
    let _ = up.join();
    if let Ok(n) = reader.join()
        && n > 0
    {
        tracing::info!("live view client {peer}: {n} messages dropped (it read too slowly)");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_subprotocol_header_is_renamed() {
        let head = "GET / HTTP/1.1\r\nHost: x\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\nX: foxglove.websocket.v1";
        let (out, renamed) = rename_subprotocol(head, LEGACY, CURRENT);
        assert!(renamed);
        assert!(
            out.contains("Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n"),
            "{out}"
        );
        assert!(out.ends_with("X: foxglove.websocket.v1"), "{out}");
        // A client that offers the new name too is left alone.
        let both =
            "GET / HTTP/1.1\r\nsec-websocket-protocol: foxglove.sdk.v1, foxglove.websocket.v1";
        assert_eq!(
            rename_subprotocol(both, LEGACY, CURRENT),
            (both.to_string(), false)
        );
    }

    fn frame(fin: bool, opcode: u8, payload: &[u8]) -> Vec<u8> {
        let mut f = vec![(u8::from(fin) << 7) | opcode];
        match payload.len() {
            n if n < 126 => f.push(n as u8),
            n if n <= 0xFFFF => {
                f.push(126);
                f.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                f.push(127);
                f.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        f.extend_from_slice(payload);
        f
    }

    /// Whole messages come out of any split of the stream; only MessageData may be dropped.
    #[test]
    fn messages_are_whole_and_only_data_is_droppable() {
        let data = frame(true, 2, &[1, 9, 9, 9]);
        let big = frame(true, 2, &[1; 70_000]);
        let other_binary = frame(true, 2, &[2, 0, 0]);
        let text = frame(true, 1, b"{\"op\":\"advertise\"}");
        let (first, last) = (frame(false, 1, b"{\"op\""), frame(true, 0, b":1}"));
        let ping = frame(true, 9, b"");
        let stream: Vec<u8> = [&data, &big, &other_binary, &text, &first, &ping, &last]
            .iter()
            .flat_map(|f| f.iter().copied())
            .collect();
        for split in [1, 7, 1000, stream.len()] {
            let mut m = Messages::new(Vec::new());
            let mut out = Vec::new();
            for chunk in stream.chunks(split) {
                m.buf.extend_from_slice(chunk);
                while let Some(msg) = m.next().unwrap() {
                    out.push(msg);
                }
            }
            let kinds: Vec<(usize, bool)> =
                out.iter().map(|m| (m.bytes.len(), m.droppable)).collect();
            assert_eq!(
                kinds,
                vec![
                    (data.len(), true),
                    (big.len(), true),
                    (other_binary.len(), false),
                    (text.len(), false),
                    (ping.len(), false),
                    (first.len() + last.len(), false),
                ],
                "split {split}"
            );
        }
    }

    #[test]
    fn a_full_outbox_drops_the_oldest_data_first_and_never_control() {
        let o = Outbox {
            state: Mutex::new((VecDeque::new(), false)),
            ready: Condvar::new(),
            capacity: 2,
        };
        let m = |b: u8, droppable| Message {
            bytes: vec![b],
            droppable,
        };
        assert_eq!(o.push(m(1, false)), 0);
        assert_eq!(o.push(m(2, true)), 0);
        assert_eq!(o.push(m(3, true)), 1, "drops 2");
        assert_eq!(o.push(m(4, false)), 1, "drops 3");
        assert_eq!(o.push(m(5, true)), 1, "nothing older to drop: 5 itself");
        o.close();
        let left: Vec<u8> = std::iter::from_fn(|| o.pop()).map(|m| m.bytes[0]).collect();
        assert_eq!(left, vec![1, 4]);
    }

    /// A client that never reads does not hold the server up: its outbox drops (counted), and
    /// what it finally reads are whole messages, the newest ones.
    #[test]
    fn a_stalled_client_never_blocks_the_server_and_its_drops_are_counted() {
        const FRAMES: usize = 400;
        let fake = TcpListener::bind("127.0.0.1:0").unwrap();
        let inner = fake.local_addr().unwrap();
        let server = std::thread::spawn(move || {
            let (mut s, _) = fake.accept().unwrap();
            let (head, _) = read_head(&mut s).unwrap();
            let head = String::from_utf8_lossy(&head).into_owned();
            assert!(head.contains("foxglove.sdk.v1"), "{head}");
            s.write_all(
                b"HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n",
            )
            .unwrap();
            let mut payload = vec![0u8; 64 * 1024];
            for i in 0..FRAMES {
                payload[0] = 1;
                payload[1] = i as u8;
                s.write_all(&frame(true, 2, &payload)).unwrap();
            }
            let started = std::time::Instant::now();
            s.write_all(&frame(true, 8, b"")).unwrap();
            started
        });
        let before = dropped();
        let public = serve("127.0.0.1:0", inner, 4).unwrap();
        let mut c = TcpStream::connect(public).unwrap();
        c.write_all(b"GET / HTTP/1.1\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n")
            .unwrap();
        let (answer, rest) = read_head(&mut c).unwrap();
        let answer = String::from_utf8_lossy(&answer).into_owned();
        assert!(
            answer.contains("Sec-WebSocket-Protocol: foxglove.websocket.v1"),
            "{answer}"
        );
        // 26 MB sent while the client reads nothing: far more than any socket buffer.
        let start = std::time::Instant::now();
        while !server.is_finished() {
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "the server is held up by a client that does not read"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        server.join().unwrap();
        std::thread::sleep(Duration::from_millis(200));
        assert!(
            dropped() > before,
            "nothing was dropped for the stalled client"
        );
        let mut m = Messages::new(rest);
        let mut got = Vec::new();
        let mut chunk = vec![0u8; 64 * 1024];
        c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        'read: loop {
            while let Some(msg) = m.next().unwrap() {
                if msg.bytes[0] & 0x0F == 8 {
                    break 'read;
                }
                got.push(msg);
            }
            let n = c.read(&mut chunk).unwrap();
            assert!(n > 0, "closed before the close frame");
            m.buf.extend_from_slice(&chunk[..n]);
        }
        assert!(
            got.iter()
                .all(|g| g.droppable && g.bytes.len() == 64 * 1024 + 10)
        );
        assert!(got.len() < FRAMES, "{} of {FRAMES}", got.len());
        // The last ones are the newest.
        assert_eq!(got.last().unwrap().bytes[11], (FRAMES - 1) as u8);
    }

    /// Issue 29, friction: idle sockets from one address cannot lock the live view out: at most
    /// 8 from it are served, and one that sends no upgrade request is closed after 3 s.
    #[test]
    fn idle_connections_are_capped_per_peer_and_closed() {
        let inner = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let inner_addr = inner.local_addr().unwrap();
        let public = serve("127.0.0.1:0", inner_addr, 16).unwrap();
        let closed_within = |s: &mut TcpStream, d: Duration| {
            s.set_read_timeout(Some(d)).unwrap();
            let mut b = [0u8; 1];
            matches!(s.read(&mut b), Ok(0))
        };
        let mut idle: Vec<TcpStream> = (0..MAX_PER_PEER)
            .map(|_| TcpStream::connect(public).unwrap())
            .collect();
        std::thread::sleep(Duration::from_millis(200));
        let mut ninth = TcpStream::connect(public).unwrap();
        assert!(
            closed_within(&mut ninth, Duration::from_secs(2)),
            "the 9th is refused"
        );
        for s in &mut idle {
            assert!(closed_within(s, HANDSHAKE_TIMEOUT + Duration::from_secs(2)));
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut later = TcpStream::connect(public).unwrap();
        assert!(
            !closed_within(&mut later, Duration::from_millis(500)),
            "room again once the idle ones were closed"
        );
        drop(inner);
    }
}
