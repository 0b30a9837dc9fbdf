//! A WebSocket over a blocking TCP stream, polled: reads wait at most one
//! poll interval, so the owner can interleave its own work (a reply that
//! became ready, a keepalive ping) and notices a silent peer.

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

/// How long one read waits before the owner gets control back.
pub(crate) const POLL: Duration = Duration::from_millis(20);

#[derive(Debug)]
pub(crate) enum ConnError {
    /// The peer closed the connection (or the socket went away).
    Closed,
    /// Nothing heard from the peer for this long.
    Dead(Duration),
    /// A frame over the size limit.
    TooLarge(String),
    Other(String),
}

impl std::fmt::Display for ConnError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Closed => write!(f, "connection closed"),
            Self::Dead(d) => write!(f, "peer silent for {:.1} s", d.as_secs_f64()),
            Self::TooLarge(m) => write!(f, "frame too large: {m}"),
            Self::Other(m) => write!(f, "{m}"),
        }
    }
}

pub(crate) fn ws_config(max_frame: usize) -> WebSocketConfig {
    WebSocketConfig::default()
        .max_message_size(Some(max_frame))
        .max_frame_size(Some(max_frame))
}

/// A TCP stream whose reads fail once a deadline has passed: the whole
/// handshake must arrive by then, however slowly a peer trickles bytes
/// (each read waits only for what is left). Without a deadline it is the
/// plain stream.
pub(crate) struct Stream {
    tcp: TcpStream,
    deadline: Option<Instant>,
}

impl Stream {
    pub(crate) fn with_deadline(tcp: TcpStream, within: Duration) -> Self {
        Self {
            tcp,
            deadline: Some(Instant::now() + within),
        }
    }

    pub(crate) fn tcp(&self) -> &TcpStream {
        &self.tcp
    }
}

impl Read for Stream {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if let Some(deadline) = self.deadline {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(std::io::Error::new(
                    ErrorKind::TimedOut,
                    "the WebSocket handshake did not complete in time",
                ));
            }
            self.tcp.set_read_timeout(Some(left))?;
        }
        self.tcp.read(buf)
    }
}

impl Write for Stream {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.tcp.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.tcp.flush()
    }
}

pub(crate) struct Conn {
    ws: WebSocket<Stream>,
    last_heard: Instant,
    last_ping: Instant,
    dead_after: Duration,
    ping_every: Duration,
}

impl Conn {
    /// Takes over a WebSocket whose handshake is done: its stream's
    /// deadline is lifted, reads wait one poll interval each.
    pub(crate) fn new(
        mut ws: WebSocket<Stream>,
        dead_after: Duration,
        ping_every: Duration,
    ) -> Result<Self, ConnError> {
        ws.get_mut().deadline = None;
        let s = ws.get_ref().tcp();
        s.set_read_timeout(Some(POLL))
            .and_then(|_| s.set_write_timeout(Some(dead_after)))
            .and_then(|_| s.set_nodelay(true))
            .map_err(|e| ConnError::Other(format!("socket options: {e}")))?;
        let now = Instant::now();
        Ok(Self {
            ws,
            last_heard: now,
            last_ping: now,
            dead_after,
            ping_every,
        })
    }

    /// When the peer was last heard from (any frame, keepalives included).
    pub(crate) fn last_heard(&self) -> Instant {
        self.last_heard
    }

    /// How long one [`Self::poll`] waits for data (default [`POLL`]).
    pub(crate) fn set_poll(&mut self, d: Duration) -> Result<(), ConnError> {
        self.ws
            .get_ref()
            .tcp()
            .set_read_timeout(Some(d))
            .map_err(|e| ConnError::Other(format!("socket options: {e}")))
    }

    /// One data message (binary or text) if one arrives within [`POLL`];
    /// keepalive frames are handled here. Also sends a ping when one is due
    /// and fails once the peer has been silent for `dead_after`.
    pub(crate) fn poll(&mut self) -> Result<Option<Message>, ConnError> {
        let got = match self.ws.read() {
            Ok(m) => Some(m),
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) =>
            {
                None
            }
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Err(ConnError::Closed)
            }
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    ErrorKind::ConnectionReset
                        | ErrorKind::BrokenPipe
                        | ErrorKind::UnexpectedEof
                        | ErrorKind::ConnectionAborted
                ) =>
            {
                return Err(ConnError::Closed)
            }
            Err(tungstenite::Error::Capacity(e)) => {
                self.close_too_large(&e.to_string());
                return Err(ConnError::TooLarge(e.to_string()));
            }
            Err(e) => return Err(ConnError::Other(e.to_string())),
        };
        if let Some(m) = &got {
            self.last_heard = Instant::now();
            if matches!(m, Message::Ping(_)) {
                // tungstenite queued the pong; send it now.
                self.flush()?;
            }
        }
        self.keepalive()?;
        Ok(got.filter(|m| matches!(m, Message::Binary(_) | Message::Text(_))))
    }

    fn keepalive(&mut self) -> Result<(), ConnError> {
        let silent = self.last_heard.elapsed();
        if silent > self.dead_after {
            return Err(ConnError::Dead(silent));
        }
        if self.last_ping.elapsed() >= self.ping_every {
            self.last_ping = Instant::now();
            self.send(Message::Ping(Vec::new().into()))?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), ConnError> {
        match self.ws.flush() {
            Ok(()) => Ok(()),
            Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => Ok(()),
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                Err(ConnError::Closed)
            }
            Err(e) => Err(ConnError::Other(e.to_string())),
        }
    }

    pub(crate) fn send(&mut self, m: Message) -> Result<(), ConnError> {
        match self.ws.send(m) {
            Ok(()) => Ok(()),
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                Err(ConnError::Closed)
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == ErrorKind::WouldBlock => {
                // Partly written: the rest goes out with the next flush.
                self.flush()
            }
            Err(e) => Err(ConnError::Other(e.to_string())),
        }
    }

    pub(crate) fn send_binary(&mut self, bytes: Vec<u8>) -> Result<(), ConnError> {
        self.send(Message::binary(bytes))
    }

    /// After an oversized frame: close code 1009 (message too big), then
    /// the rest of the frame is read and dropped, so that the peer sees the
    /// close rather than a reset (closing a socket with unread data resets
    /// it). Best effort, bounded in time.
    fn close_too_large(&mut self, why: &str) {
        let frame = tungstenite::protocol::CloseFrame {
            code: tungstenite::protocol::frame::coding::CloseCode::Size,
            reason: why.chars().take(100).collect::<String>().into(),
        };
        let _ = self.ws.close(Some(frame));
        let _ = self.ws.flush();
        let tcp = self.ws.get_ref().tcp();
        let _ = tcp.shutdown(std::net::Shutdown::Write);
        let _ = tcp.set_read_timeout(Some(Duration::from_millis(200)));
        let started = Instant::now();
        let mut sink = [0u8; 64 << 10];
        let mut reader = tcp;
        while started.elapsed() < Duration::from_secs(2) {
            match reader.read(&mut sink) {
                Ok(0) | Err(_) => break,
                Ok(_) => {}
            }
        }
    }

    /// Closes politely (best effort).
    pub(crate) fn close(mut self, reason: &str) {
        self.close_ref(reason);
    }

    /// [`Conn::close`] for a connection the caller still holds (it is
    /// dropped later).
    pub(crate) fn close_ref(&mut self, reason: &str) {
        let frame = tungstenite::protocol::CloseFrame {
            code: tungstenite::protocol::frame::coding::CloseCode::Policy,
            reason: reason.chars().take(100).collect::<String>().into(),
        };
        let _ = self.ws.close(Some(frame));
        let _ = self.ws.flush();
    }
}
