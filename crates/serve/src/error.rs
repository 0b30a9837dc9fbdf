use thiserror::Error;

#[derive(Debug, Error)]
pub enum ServeError {
    #[error("config: {0}")]
    Config(String),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("websocket: {0}")]
    WebSocket(String),
    #[error(transparent)]
    Wire(#[from] expo_wire::WireError),
    #[error(transparent)]
    Learner(#[from] expo_learner::LearnerError),
    #[error("server refused: {0}")]
    Refused(String),
    #[error("no reply from {what} within {seconds:.1} s")]
    Timeout { what: String, seconds: f64 },
    #[error("the learner thread stopped")]
    LearnerGone,
}

impl From<tungstenite::Error> for ServeError {
    fn from(e: tungstenite::Error) -> Self {
        Self::WebSocket(e.to_string())
    }
}
