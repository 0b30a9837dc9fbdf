//! A WebSocket over a blocking TCP stream, polled: reads wait at most one
//! poll interval, so the owner can interleave its own work (a reply that
//! became ready, a keepalive ping) and notices a silent peer.

use std::io::ErrorKind;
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

pub(crate) struct Conn {
    ws: WebSocket<TcpStream>,
    last_heard: Instant,
    last_ping: Instant,
    dead_after: Duration,
    ping_every: Duration,
}

impl Conn {
    pub(crate) fn new(
        ws: WebSocket<TcpStream>,
        dead_after: Duration,
        ping_every: Duration,
    ) -> Result<Self, ConnError> {
        let s = ws.get_ref();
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

    /// How long one [`Self::poll`] waits for data (default [`POLL`]).
    pub(crate) fn set_poll(&mut self, d: Duration) -> Result<(), ConnError> {
        self.ws
            .get_ref()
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
            Err(tungstenite::Error::Capacity(e)) => return Err(ConnError::TooLarge(e.to_string())),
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

    /// Closes politely (best effort).
    pub(crate) fn close(mut self, reason: &str) {
        let frame = tungstenite::protocol::CloseFrame {
            code: tungstenite::protocol::frame::coding::CloseCode::Policy,
            reason: reason.chars().take(100).collect::<String>().into(),
        };
        let _ = self.ws.close(Some(frame));
        let _ = self.ws.flush();
    }
}
