//! Both names of the Foxglove WebSocket protocol on one port.
//!
//! The protocol was `foxglove.websocket.v1`; the foxglove SDK (the `foxglove` crate) renamed it
//! `foxglove.sdk.v1` and accepts only the new names, although the messages are the same
//! (foxglove/ros-foxglove-bridge#382, lichtblick-suite/lichtblick#819). Lichtblick, older Foxglove
//! versions and foxglove_bridge-era clients still offer only the old name and would get an HTTP
//! 400. So the viewer listens here and hands each connection to the crate's server on a loopback
//! port: it renames the offered subprotocol in the client's upgrade request, renames it back in
//! the server's answer, and then only copies bytes. A client that offers the new name passes
//! unchanged. Backpressure is kept: a client that reads slowly blocks its copy, the server's
//! socket fills, and the crate's per-client queue drops its oldest messages as it would anyway.

use anyhow::{Context, Result};
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::time::Duration;

/// The old name, and the one the crate accepts.
pub const LEGACY: &str = "foxglove.websocket.v1";
pub const CURRENT: &str = "foxglove.sdk.v1";

/// An HTTP upgrade request or answer is a few hundred bytes; more is not a WebSocket client.
const MAX_HEAD: usize = 16 * 1024;
/// Connections served at once (two threads each); more are closed at once.
const MAX_CONNECTIONS: usize = 32;

/// Listens on `public` and forwards every connection to the server at `inner`. Returns the
/// address bound (port 0 picks one); the accepting thread runs until the process exits.
pub fn serve(public: &str, inner: SocketAddr) -> Result<SocketAddr> {
    let listener =
        TcpListener::bind(public).with_context(|| format!("cannot listen on {public}"))?;
    let bound = listener.local_addr()?;
    let open = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    std::thread::Builder::new()
        .name("live-accept".into())
        .spawn(move || {
            use std::sync::atomic::Ordering::SeqCst;
            for client in listener.incoming().flatten() {
                if open.fetch_add(1, SeqCst) >= MAX_CONNECTIONS {
                    open.fetch_sub(1, SeqCst);
                    tracing::warn!(
                        "live view: more than {MAX_CONNECTIONS} connections, refusing one"
                    );
                    continue;
                }
                let mine = open.clone();
                let spawned =
                    std::thread::Builder::new()
                        .name("live-conn".into())
                        .spawn(move || {
                            if let Err(e) = forward(client, inner) {
                                tracing::debug!("live view connection: {e:#}");
                            }
                            mine.fetch_sub(1, SeqCst);
                        });
                if spawned.is_err() {
                    open.fetch_sub(1, SeqCst);
                    tracing::warn!("live view: cannot start a connection's thread");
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

fn forward(mut client: TcpStream, inner: SocketAddr) -> Result<()> {
    client.set_read_timeout(Some(Duration::from_secs(10)))?;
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
    client.write_all(&rest)?;
    client.set_read_timeout(None)?;
    server.set_read_timeout(None)?;
    let (mut c2, mut s2) = (client.try_clone()?, server.try_clone()?);
    let up = std::thread::Builder::new()
        .name("live-up".into())
        .spawn(move || {
            let _ = std::io::copy(&mut c2, &mut s2);
            let _ = s2.shutdown(Shutdown::Write);
        })?;
    let _ = std::io::copy(&mut server, &mut client);
    let _ = client.shutdown(Shutdown::Both);
    let _ = up.join();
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
}
