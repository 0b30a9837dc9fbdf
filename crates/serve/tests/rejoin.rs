//! The actor link against a scripted server that drops the connection at
//! chosen points: a connection lost again while re-joining the open episode
//! (a server restarting twice in quick succession) is retried, and only the
//! steps the server does not hold are sent again.

use std::collections::BTreeMap;
use std::net::{TcpListener, TcpStream};
use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use expo_core::{Action, Observation, Source, StepRecord};
use expo_learner::actor::Link;
use expo_serve::{ActorOptions, RemoteLink};
use expo_wire::actor::{ActorMessage, ServerMessage, PROTOCOL_VERSION};
use tungstenite::{Message, WebSocket};

type Ws = WebSocket<TcpStream>;

/// The next binary message from the actor (keepalives skipped); `None`
/// once the actor has gone.
fn next(ws: &mut Ws) -> Option<ActorMessage> {
    loop {
        match ws.read() {
            Ok(Message::Binary(b)) => {
                return Some(ActorMessage::decode(&b, 1 << 30).expect("a decodable message"))
            }
            Ok(_) => continue,
            Err(_) => return None,
        }
    }
}

fn answer(ws: &mut Ws, m: &ServerMessage) {
    ws.send(Message::binary(m.encode())).expect("reply sent");
}

fn begun(durable: u64) -> ServerMessage {
    ServerMessage::Begun {
        episode: 0,
        online_steps: 0,
        durable,
        recent_episodes: 0,
        recent_failures: 0,
        human_steps: 0,
    }
}

/// What one scripted connection does after its hello is welcomed.
#[derive(Clone, Copy)]
enum Script {
    /// Begins episode 0, then hangs up on the first batch of steps.
    BeginThenDropSteps,
    /// Hangs up on the re-join of the open episode.
    DropRejoin,
    /// Re-joins saying the first `held` steps are durable, then
    /// acknowledges every batch.
    RejoinHolding(u64),
}

/// What the scripted server saw: per connection, its messages after hello.
type Seen = Vec<Vec<String>>;

fn serve(listener: TcpListener, scripts: Vec<Script>, seen: mpsc::Sender<Seen>) {
    let mut log: Seen = Vec::new();
    for script in scripts {
        let (stream, _) = listener.accept().expect("the actor connects");
        let mut ws = tungstenite::accept(stream).expect("handshake");
        let mut msgs = Vec::new();
        match next(&mut ws) {
            Some(ActorMessage::Hello { protocol, .. }) => assert_eq!(protocol, PROTOCOL_VERSION),
            other => panic!("expected hello, got {other:?}"),
        }
        answer(
            &mut ws,
            &ServerMessage::Welcome {
                protocol: PROTOCOL_VERSION,
                server: "scripted".into(),
                durable: Vec::new(),
                next_episode: Some(0),
            },
        );
        while let Some(m) = next(&mut ws) {
            match (&m, script) {
                (ActorMessage::BeginEpisode { .. }, Script::BeginThenDropSteps) => {
                    msgs.push("begin".to_string());
                    answer(&mut ws, &begun(0));
                }
                (
                    ActorMessage::Steps {
                        first_seq, steps, ..
                    },
                    Script::BeginThenDropSteps,
                ) => {
                    msgs.push(format!("steps {first_seq}+{}", steps.len()));
                    break;
                }
                (ActorMessage::BeginEpisode { .. }, Script::DropRejoin) => {
                    msgs.push("begin".to_string());
                    break;
                }
                (ActorMessage::BeginEpisode { .. }, Script::RejoinHolding(held)) => {
                    msgs.push("begin".to_string());
                    answer(&mut ws, &begun(held));
                }
                (
                    ActorMessage::Steps {
                        episode,
                        first_seq,
                        steps,
                    },
                    Script::RejoinHolding(_),
                ) => {
                    msgs.push(format!("steps {first_seq}+{}", steps.len()));
                    answer(
                        &mut ws,
                        &ServerMessage::Ack {
                            episode: *episode,
                            durable: first_seq + steps.len() as u64,
                        },
                    );
                }
                (other, _) => panic!("unexpected {other:?}"),
            }
        }
        log.push(msgs);
        // Dropping `ws` closes the TCP connection without a close frame:
        // to the actor the server has vanished.
    }
    seen.send(log).expect("the test waits");
}

fn step(i: usize) -> StepRecord {
    StepRecord {
        observation: Observation {
            cameras: BTreeMap::new(),
            proprio: vec![i as f32],
        },
        action: Action::new(vec![0.0; 4]),
        source: Source::Policy,
        reward: 0.0,
        terminated: false,
        truncated: false,
        success: false,
    }
}

#[test]
fn a_connection_lost_while_re_joining_is_retried_and_only_unheld_steps_are_resent() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = mpsc::channel();
    let server = thread::spawn(move || {
        serve(
            listener,
            vec![
                Script::BeginThenDropSteps,
                Script::DropRejoin,
                Script::RejoinHolding(1),
            ],
            tx,
        )
    });

    let mut opts = ActorOptions::new(&format!("ws://{addr}"), "a0", "fp", 4);
    opts.reconnect_for = Duration::from_secs(20);
    let mut link = RemoteLink::connect(opts, 0).expect("the first connection");
    let ticket = link.begin_episode(&|n| 100 + n).expect("episode begun");
    assert_eq!((ticket.index, ticket.seed), (0, 100));
    for i in 0..3 {
        link.record(step(i)).unwrap();
    }
    // The server hangs up on these steps, then on the re-join; the third
    // connection holds one step already.
    link.flush_steps()
        .expect("a second drop while re-joining is retried, not fatal");

    assert_eq!(
        link.reconnects, 2,
        "two reconnections after the first connection"
    );
    assert_eq!(
        link.already_held, 1,
        "the step the server held is not sent again"
    );
    assert_eq!(link.acknowledged, 3);
    drop(link);
    let seen = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the server's log");
    server.join().unwrap();
    assert_eq!(
        seen,
        vec![
            vec!["begin".to_string(), "steps 0+3".to_string()],
            vec!["begin".to_string()],
            vec!["begin".to_string(), "steps 1+2".to_string()],
        ]
    );
}

#[test]
fn a_server_that_always_drops_the_re_join_is_given_up_on_after_reconnect_for() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let mut scripts = vec![Script::BeginThenDropSteps];
    scripts.extend(std::iter::repeat_n(Script::DropRejoin, 10_000));
    let (tx, _rx) = mpsc::channel();
    // Never joined: it waits for connections that stop coming.
    thread::spawn(move || serve(listener, scripts, tx));

    let (done, outcome) = mpsc::channel();
    thread::spawn(move || {
        let mut opts = ActorOptions::new(&format!("ws://{addr}"), "a0", "fp", 4);
        opts.reconnect_for = Duration::from_millis(500);
        let mut link = RemoteLink::connect(opts, 0).expect("the first connection");
        link.begin_episode(&|n| n).expect("episode begun");
        link.record(step(0)).unwrap();
        let _ = done.send(link.flush_steps().map_err(|e| e.to_string()));
    });
    let err = outcome
        .recv_timeout(Duration::from_secs(30))
        .expect("the link gives up instead of retrying forever")
        .expect_err("no re-join ever succeeds");
    assert!(err.contains("re-joining"), "{err}");
}
