//! A client of the server in Rust: what `eval sim --remote` drives the closed loop through,
//! so the loop in process and the loop over the wire can be compared decision for decision.

use std::net::TcpStream;
use std::sync::Mutex;

use rmpv::Value;
use sparkvla_data::loader::CameraImage;
use sparkvla_model::bundle::PolicyManifest;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

use crate::protocol::{Frame, byte_array, encode, float_array, map};
use crate::session::{CHUNK, COMMAND, CONTROL, INSTRUCTION, REQUEST, STATE};

/// What can go wrong talking to a server.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The connection failed or broke.
    #[error("{url}: {message}")]
    Connection {
        /// The server.
        url: String,
        /// What happened.
        message: String,
    },
    /// The server answered a request with an error (its text frame).
    #[error("{url} refused the request: {message}")]
    Refused {
        /// The server.
        url: String,
        /// The server's text.
        message: String,
    },
}

/// One connection to a policy server: one episode at a time.
#[derive(Debug)]
pub struct PolicyClient {
    url: String,
    socket: Mutex<WebSocket<MaybeTlsStream<TcpStream>>>,
    manifest: PolicyManifest,
}

impl PolicyClient {
    /// Connects to `url` (`ws://host:port`) and reads the metadata frame.
    pub fn connect(url: &str) -> Result<Self, ClientError> {
        let broken = |message: String| ClientError::Connection { url: url.to_owned(), message };
        let (mut socket, _) = tungstenite::connect(url).map_err(|e| broken(e.to_string()))?;
        let metadata = match socket.read().map_err(|e| broken(e.to_string()))? {
            Message::Binary(bytes) => bytes,
            other => return Err(broken(format!("expected the metadata frame, got {other:?}"))),
        };
        let value =
            rmpv::decode::read_value(&mut &metadata[..]).map_err(|e| broken(format!("metadata: {e}")))?;
        let Value::Map(entries) = value else { return Err(broken("metadata is not a map".into())) };
        // `policy.json` is the metadata less the server's own settings.
        let json: serde_json::Map<String, serde_json::Value> = entries
            .iter()
            .filter(|(k, _)| k.as_str() != Some("server"))
            .filter_map(|(k, v)| Some((k.as_str()?.to_owned(), to_json(v))))
            .collect();
        let manifest = serde_json::from_value(serde_json::Value::Object(json))
            .map_err(|e| broken(format!("metadata is not a policy.json: {e}")))?;
        Ok(Self { url: url.to_owned(), socket: Mutex::new(socket), manifest })
    }

    /// The served bundle's `policy.json`.
    pub fn manifest(&self) -> &PolicyManifest {
        &self.manifest
    }

    /// Starts a new episode on the connection.
    pub fn start_episode(&self) -> Result<(), ClientError> {
        self.request(map(vec![(CONTROL, Value::from("episode_start"))])).map(|_| ())
    }

    /// The next subtask's command: the planner's, or `command` as given (an oracle's), whose
    /// anchor the server keeps for the subtask's decisions.
    pub fn plan(
        &self,
        images: &[CameraImage],
        state: &[f32],
        instruction: &str,
        command: Option<&str>,
    ) -> Result<String, ClientError> {
        let mut entries = observation(images, state);
        entries.push((REQUEST, Value::from("plan")));
        entries.push((INSTRUCTION, Value::from(instruction)));
        if let Some(command) = command {
            entries.push((COMMAND, Value::from(command)));
        }
        let reply = self.request(map(entries))?;
        self.field(&reply, COMMAND)?.text(COMMAND).map_err(|e| self.refused(e.to_string()))
    }

    /// The selector's scores `s_0..s_H` of a chunk (`H × action_dim` values), without the
    /// server's STOP window.
    pub fn scores(
        &self,
        images: &[CameraImage],
        state: &[f32],
        chunk: &[f32],
    ) -> Result<Vec<f32>, ClientError> {
        let mut entries = observation(images, state);
        let (h, a) = (self.manifest.horizon, self.manifest.action_dim);
        entries.push((REQUEST, Value::from("score")));
        entries.push((CHUNK, float_array(chunk, &[h, a])));
        let reply = self.request(map(entries))?;
        let frame = self.field(&reply, "scores")?;
        frame.array("scores").and_then(|a| a.floats("scores")).map_err(|e| self.refused(e.to_string()))
    }

    fn request(&self, request: Value) -> Result<Value, ClientError> {
        let broken = |message: String| ClientError::Connection { url: self.url.clone(), message };
        let mut socket = self.socket.lock().unwrap_or_else(|p| p.into_inner());
        socket.send(Message::Binary(encode(&request).into())).map_err(|e| broken(e.to_string()))?;
        loop {
            match socket.read().map_err(|e| broken(e.to_string()))? {
                Message::Binary(bytes) => {
                    return rmpv::decode::read_value(&mut &bytes[..])
                        .map_err(|e| broken(format!("reply: {e}")));
                }
                Message::Text(text) => return Err(self.refused(text.to_string())),
                Message::Close(_) => return Err(broken("the server closed the connection".into())),
                _ => continue,
            }
        }
    }

    /// A one-entry frame holding `reply[key]`, to read it with [`Frame`]'s checks.
    fn field(&self, reply: &Value, key: &str) -> Result<Frame, ClientError> {
        let Value::Map(entries) = reply else { return Err(self.refused("the reply is not a map".into())) };
        let value = entries
            .iter()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v.clone())
            .ok_or_else(|| self.refused(format!("the reply has no `{key}`")))?;
        Frame::decode(&encode(&map(vec![(key, value)]))).map_err(|e| self.refused(e.to_string()))
    }

    fn refused(&self, message: String) -> ClientError {
        ClientError::Refused { url: self.url.clone(), message }
    }
}

impl Drop for PolicyClient {
    /// Closes the connection with the closing handshake, so the server logs a clean close.
    fn drop(&mut self) {
        let socket = self.socket.get_mut().unwrap_or_else(|p| p.into_inner());
        if socket.close(None).is_ok() {
            // The server's close frame ends the handshake; anything else ends it too.
            while socket.read().is_ok() {}
        }
    }
}

fn observation<'a>(images: &'a [CameraImage], state: &[f32]) -> Vec<(&'a str, Value)> {
    let mut entries: Vec<(&str, Value)> = images
        .iter()
        .map(|image| {
            let (h, w) = (image.height as usize, image.width as usize);
            (image.camera.as_str(), byte_array(&image.rgb, &[h, w, 3]))
        })
        .collect();
    entries.push((STATE, float_array(state, &[state.len()])));
    entries
}

fn to_json(value: &Value) -> serde_json::Value {
    match value {
        Value::Nil => serde_json::Value::Null,
        Value::Boolean(b) => serde_json::Value::Bool(*b),
        Value::Integer(i) => i
            .as_u64()
            .map(serde_json::Value::from)
            .or_else(|| i.as_i64().map(serde_json::Value::from))
            .unwrap_or(serde_json::Value::Null),
        Value::F32(f) => serde_json::Value::from(f64::from(*f)),
        Value::F64(f) => serde_json::Value::from(*f),
        Value::String(s) => serde_json::Value::from(s.as_str().unwrap_or_default()),
        Value::Array(items) => serde_json::Value::Array(items.iter().map(to_json).collect()),
        Value::Map(entries) => serde_json::Value::Object(
            entries.iter().filter_map(|(k, v)| Some((k.as_str()?.to_owned(), to_json(v)))).collect(),
        ),
        Value::Binary(_) | Value::Ext(..) => serde_json::Value::Null,
    }
}
