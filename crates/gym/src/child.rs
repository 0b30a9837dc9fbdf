//! The Python child process: spawning it, one request at a time with a
//! deadline, and what to say when it dies or hangs.
//!
//! Reads never block the caller past a deadline: a reader thread owns the
//! child's stdout and hands each decoded reply over a channel, and the
//! caller waits on it with `recv_timeout`. A second thread keeps the last
//! lines of the child's stderr, because that is where a dying Python puts
//! its traceback, and an error that says "exit status: 1" alone helps no one.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use crate::protocol::{self, Blob, FrameError, Reply, ReplyFrame, Request};
use crate::{GymConfig, GymError};

/// Lines of stderr kept for error messages, and the longest line kept.
const STDERR_LINES: usize = 30;
const STDERR_LINE_CHARS: usize = 400;
/// How long a child that closed its stdout gets to exit before it is killed,
/// and how long its last stderr lines get to arrive.
const EXIT_GRACE: Duration = Duration::from_secs(2);
const STDERR_GRACE: Duration = Duration::from_secs(1);

pub(crate) struct Bridge {
    child: Child,
    stdin: Option<ChildStdin>,
    replies: Receiver<Result<Option<ReplyFrame>, FrameError>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    stderr_done: Receiver<()>,
    next_id: u64,
    /// Why the child is no longer usable, once it is not.
    gone: Option<String>,
}

impl Bridge {
    pub fn spawn(cfg: &GymConfig) -> Result<Self, GymError> {
        let python = cfg.python_executable();
        let script = cfg.bridge_script_path();
        if !script.is_file() {
            return Err(GymError::Config(format!(
                "bridge script {} not found (set bridge_script)",
                script.display()
            )));
        }
        // The script's folder goes on the path too: it holds hooks such as expo_gym_mujoco.
        let mut paths = cfg.pythonpath.clone();
        paths.extend(script.parent().map(|p| p.to_path_buf()));
        if let Some(existing) = std::env::var_os("PYTHONPATH") {
            paths.extend(std::env::split_paths(&existing));
        }
        let pythonpath = std::env::join_paths(&paths)
            .map_err(|e| GymError::Config(format!("pythonpath entry unusable: {e}")))?;
        let spawn_error = |source| GymError::Spawn {
            python: python.clone(),
            script: script.clone(),
            source,
        };
        let mut child = Command::new(&python)
            .arg(&script)
            .env("PYTHONPATH", pythonpath)
            .env("PYTHONUNBUFFERED", "1")
            // No __pycache__ folders in the source tree (python/ is not ignored by git).
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .envs(&cfg.env_vars)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(spawn_error)?;
        let (Some(stdin), Some(stdout), Some(stderr)) =
            (child.stdin.take(), child.stdout.take(), child.stderr.take())
        else {
            let _ = child.kill();
            let _ = child.wait();
            return Err(spawn_error(std::io::Error::other("child pipes missing")));
        };

        let (reply_tx, replies) = mpsc::sync_channel(1);
        thread::Builder::new()
            .name("gym-bridge-stdout".into())
            .spawn(move || {
                let mut reader = BufReader::with_capacity(1 << 16, stdout);
                loop {
                    let frame = protocol::read_reply(&mut reader);
                    let last = !matches!(frame, Ok(Some(_)));
                    if reply_tx.send(frame).is_err() || last {
                        return;
                    }
                }
            })
            .map_err(spawn_error)?;

        let tail = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_LINES)));
        let (done_tx, stderr_done) = mpsc::channel();
        let forward = cfg.forward_stderr;
        let keep = Arc::clone(&tail);
        thread::Builder::new()
            .name("gym-bridge-stderr".into())
            .spawn(move || {
                let mut reader = BufReader::new(stderr);
                let mut buf = Vec::new();
                while matches!(reader.read_until(b'\n', &mut buf), Ok(n) if n > 0) {
                    let line = String::from_utf8_lossy(&buf).trim_end().to_string();
                    buf.clear();
                    if forward {
                        eprintln!("[gym] {line}");
                    }
                    let mut tail = keep.lock().unwrap_or_else(|e| e.into_inner());
                    if tail.len() == STDERR_LINES {
                        tail.pop_front();
                    }
                    tail.push_back(line.chars().take(STDERR_LINE_CHARS).collect());
                }
                let _ = done_tx.send(());
            })
            .map_err(spawn_error)?;

        Ok(Self {
            child,
            stdin: Some(stdin),
            replies,
            stderr: tail,
            stderr_done,
            next_id: 0,
            gone: None,
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends one request and waits up to `timeout` for its reply. An error
    /// reply comes back as [`GymError::Remote`] and leaves the child usable;
    /// a dead, hung or garbled child is killed and every later call is
    /// [`GymError::Gone`].
    pub fn request(
        &mut self,
        request: &Request,
        blobs: &[Blob],
        timeout: Duration,
    ) -> Result<(Reply, Vec<Blob>), GymError> {
        if let Some(why) = &self.gone {
            return Err(GymError::Gone(why.clone()));
        }
        let kind = request.kind();
        let id = self.next_id;
        self.next_id += 1;
        let header = protocol::encode_request(id, request, blobs);
        let deadline = Instant::now() + timeout;
        let written = match self.stdin.as_mut() {
            Some(stdin) => protocol::write_frame(stdin, &header, blobs).is_ok(),
            None => false,
        };
        if !written {
            // A write fails when the child has exited (broken pipe).
            return Err(self.exited(kind));
        }
        let wait = deadline.saturating_duration_since(Instant::now());
        match self.replies.recv_timeout(wait) {
            Ok(Ok(Some(frame))) if frame.id != Some(id) => {
                let detail = match frame.reply {
                    // The bridge could not frame the request: it says why, then exits.
                    Reply::Error { message, .. } if frame.id.is_none() => message,
                    other => format!(
                        "a {} reply to request {:?}, expected {id}",
                        other.kind(),
                        frame.id
                    ),
                };
                Err(self.garbled(kind, detail))
            }
            Ok(Ok(Some(ReplyFrame {
                reply: Reply::Error { message, traceback },
                ..
            }))) => Err(GymError::Remote {
                request: kind,
                message,
                traceback,
            }),
            Ok(Ok(Some(frame))) => Ok((frame.reply, frame.blobs)),
            Ok(Ok(None)) | Err(RecvTimeoutError::Disconnected) => Err(self.exited(kind)),
            Ok(Err(FrameError::Io(e))) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                Err(self.exited(kind))
            }
            Ok(Err(e)) => Err(self.garbled(kind, e.to_string())),
            Err(RecvTimeoutError::Timeout) => {
                self.kill();
                let err = GymError::Timeout {
                    request: kind,
                    timeout,
                    stderr: self.stderr_tail(),
                };
                Err(self.give_up(err))
            }
        }
    }

    /// The child closed its stdout: it has exited or is about to.
    fn exited(&mut self, request: &'static str) -> GymError {
        let status = self.wait_exit(EXIT_GRACE);
        let (status, code) = match status {
            Some(status) => (status.to_string(), status.code()),
            None => {
                self.kill();
                (
                    "closed its stdout but kept running, so it was killed".to_string(),
                    None,
                )
            }
        };
        let err = GymError::Crashed {
            request,
            status,
            code,
            stderr: self.stderr_tail(),
        };
        self.give_up(err)
    }

    fn garbled(&mut self, request: &'static str, detail: String) -> GymError {
        self.kill();
        let err = GymError::Protocol {
            request,
            detail,
            stderr: self.stderr_tail(),
        };
        self.give_up(err)
    }

    fn give_up(&mut self, err: GymError) -> GymError {
        self.gone = Some(err.to_string());
        err
    }

    fn wait_exit(&mut self, grace: Duration) -> Option<ExitStatus> {
        let until = Instant::now() + grace;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => return Some(status),
                Ok(None) if Instant::now() < until => thread::sleep(Duration::from_millis(10)),
                _ => return None,
            }
        }
    }

    fn kill(&mut self) {
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// The child's last stderr lines, once its stderr has closed (or after a grace period).
    fn stderr_tail(&self) -> String {
        let _ = self.stderr_done.recv_timeout(STDERR_GRACE);
        let tail = self.stderr.lock().unwrap_or_else(|e| e.into_inner());
        tail.iter().map(|l| format!("  {l}\n")).collect()
    }

    /// Asks the child to close its env and exit; kills it if it does not.
    pub fn close(&mut self, timeout: Duration) -> Result<(), GymError> {
        let result = self.request(&Request::Close, &[], timeout).map(|_| ());
        self.stdin = None;
        if self.wait_exit(timeout).is_none() {
            self.kill();
        }
        self.gone.get_or_insert_with(|| "it was closed".to_string());
        result
    }
}

impl Drop for Bridge {
    /// Closing stdin tells the bridge to exit; a child that has not exited
    /// shortly after is killed, and either way it is reaped.
    fn drop(&mut self) {
        self.stdin = None;
        if self.wait_exit(Duration::from_millis(500)).is_none() {
            self.kill();
        }
    }
}
