//! The websocket server: one thread and one [`Session`] per connection, models shared
//! through a small pool so that two connections infer at once on two cores.

use std::net::{TcpListener, TcpStream};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use rmpv::Value;
use serde::Serialize;
use sparkvla_model::runtime::PolicyRuntime;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::protocol::{Frame, encode, from_json, map};
use crate::session::{DecisionSettings, Session, SessionError};

/// How long a new connection may take for its websocket handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// What the server was started with.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// How decisions are read from the scores.
    pub decisions: DecisionSettings,
    /// The largest frame a client may send.
    pub max_message_bytes: usize,
}

/// What one connection did, for its log line.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct ConnectionSummary {
    /// Requests answered with a result.
    pub answered: u64,
    /// Requests answered with an error text frame.
    pub refused: u64,
}

/// The models, one copy per core that may infer at once.
#[derive(Debug)]
pub struct RuntimePool {
    runtimes: Vec<Mutex<PolicyRuntime>>,
}

impl RuntimePool {
    /// A pool of the given runtimes (at least one).
    pub fn new(runtimes: Vec<PolicyRuntime>) -> Self {
        assert!(!runtimes.is_empty(), "a pool needs a runtime");
        Self { runtimes: runtimes.into_iter().map(Mutex::new).collect() }
    }

    /// The first free runtime, or (all busy) the one `hint` names, waiting for it.
    fn acquire(&self, hint: usize) -> MutexGuard<'_, PolicyRuntime> {
        for runtime in &self.runtimes {
            if let Ok(guard) = runtime.try_lock() {
                return guard;
            }
        }
        // A panic while a runtime was held leaves its models as they were: reuse it.
        self.runtimes[hint % self.runtimes.len()].lock().unwrap_or_else(|p| p.into_inner())
    }

    fn manifest_json(&self) -> serde_json::Value {
        let runtime = self.acquire(0);
        serde_json::to_value(runtime.manifest()).expect("the manifest serialises")
    }
}

/// Serves `pool` on `listener` until the process ends, one thread per connection;
/// `log` gets one line per connection when it closes.
pub fn serve(
    listener: TcpListener,
    pool: Arc<RuntimePool>,
    options: ServeOptions,
    log: Arc<dyn Fn(&str) + Send + Sync>,
) -> std::io::Result<()> {
    let metadata = Arc::new(metadata(&pool, &options));
    for (index, stream) in listener.incoming().enumerate() {
        let Ok(stream) = stream else { continue };
        let (pool, options, log, metadata) = (pool.clone(), options.clone(), log.clone(), metadata.clone());
        std::thread::spawn(move || {
            let peer = stream.peer_addr().map_or_else(|_| "?".to_owned(), |a| a.to_string());
            let line = match connection(stream, &pool, &options, &metadata, index) {
                Ok(summary) => format!(
                    "connection {peer}: {} answered, {} refused, closed",
                    summary.answered, summary.refused
                ),
                Err(e) => format!("connection {peer}: {e}"),
            };
            log(&line);
        });
    }
    Ok(())
}

/// The metadata frame sent on connect: `policy.json` and the decision settings.
fn metadata(pool: &RuntimePool, options: &ServeOptions) -> Vec<u8> {
    let settings = &options.decisions;
    let mut entries = match from_json(&pool.manifest_json()) {
        Value::Map(entries) => entries,
        _ => unreachable!("the manifest is a JSON object"),
    };
    entries.push((
        Value::from("server"),
        map(vec![
            ("confirmations", Value::from(settings.confirmations as u64)),
            ("unconfirmed_actions", Value::from(settings.unconfirmed_actions as u64)),
            ("hold_while_unconfirmed", Value::Boolean(settings.hold_while_unconfirmed)),
            ("max_prefix", Value::from(settings.max_prefix as u64)),
            ("threshold", Value::F64(f64::from(settings.threshold))),
        ]),
    ));
    encode(&Value::Map(entries))
}

fn connection(
    stream: TcpStream,
    pool: &RuntimePool,
    options: &ServeOptions,
    metadata: &[u8],
    index: usize,
) -> Result<ConnectionSummary, String> {
    stream.set_nodelay(true).map_err(|e| e.to_string())?;
    stream.set_read_timeout(Some(HANDSHAKE_TIMEOUT)).map_err(|e| e.to_string())?;
    let config = WebSocketConfig::default()
        .max_message_size(Some(options.max_message_bytes))
        .max_frame_size(Some(options.max_message_bytes));
    let mut socket =
        tungstenite::accept_with_config(stream, Some(config)).map_err(|e| format!("handshake: {e}"))?;
    // After the handshake a client may think for as long as it likes between requests.
    socket.get_ref().set_read_timeout(None).map_err(|e| e.to_string())?;
    send(&mut socket, Message::Binary(metadata.to_vec().into()))?;
    let mut session = Session::default();
    let mut summary = ConnectionSummary::default();
    loop {
        let reply = match socket.read() {
            Ok(Message::Binary(bytes)) => answer(&bytes, &mut session, pool, options, index),
            Ok(Message::Text(_)) => Err("frames are binary msgpack maps, not text".to_owned()),
            Ok(Message::Close(_)) => break,
            Ok(_) => continue,
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => break,
            Err(tungstenite::Error::Capacity(e)) => {
                // The frame was not read whole, so the stream cannot go on: say why, then close.
                let _ =
                    send(&mut socket, Message::Text(format!("`<frame>`: {e} (--max-message-bytes)").into()));
                let _ = socket.close(None);
                summary.refused += 1;
                return Ok(summary);
            }
            Err(e) => return Err(format!("{e} after {} requests", summary.answered + summary.refused)),
        };
        match reply {
            Ok(bytes) => {
                summary.answered += 1;
                send(&mut socket, Message::Binary(bytes.into()))?;
            }
            Err(text) => {
                summary.refused += 1;
                send(&mut socket, Message::Text(text.into()))?;
            }
        }
    }
    Ok(summary)
}

/// One request's reply: a msgpack frame, or the error text for a text frame.
fn answer(
    bytes: &[u8],
    session: &mut Session,
    pool: &RuntimePool,
    options: &ServeOptions,
    index: usize,
) -> Result<Vec<u8>, String> {
    let frame = Frame::decode(bytes).map_err(|e| e.to_string())?;
    let runtime = pool.acquire(index);
    // Inputs are checked before the models see them; a panic past that is answered, not fatal.
    let outcome = catch_unwind(AssertUnwindSafe(|| session.answer(&frame, &runtime, &options.decisions)));
    match outcome {
        Ok(Ok(value)) => Ok(encode(&value)),
        Ok(Err(SessionError::Request(e))) => Err(e.to_string()),
        Ok(Err(SessionError::Model(e))) => Err(e.to_string()),
        Err(_) => {
            *session = Session::default();
            Err("`<frame>`: the policy failed on this request; the episode was reset".to_owned())
        }
    }
}

fn send(socket: &mut WebSocket<TcpStream>, message: Message) -> Result<(), String> {
    socket.send(message).map_err(|e| e.to_string())
}
