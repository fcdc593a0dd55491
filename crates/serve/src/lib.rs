//! `sparkvla serve`: a policy bundle behind openpi's websocket policy protocol, so a
//! harness written against `openpi_client.WebsocketClientPolicy` (LIBERO, RoboCerebra and
//! real-robot scripts) drives the selector unchanged.
//!
//! On connect the server sends one binary msgpack frame of metadata (`policy.json` and the
//! decision settings). Then each binary frame from the client is one request, a msgpack map
//! with numpy arrays as `msgpack_numpy` writes them, answered by one binary frame:
//!
//! - **plan** (`"request": "plan"`, at a subtask's onset): the cameras of `policy.json` as
//!   `uint8 [S, S, 3]`, `observation.state`, `instruction` (or openpi's `prompt`), optional
//!   `history` → `{"command", "subtask"}`; the anchor stays with the connection;
//! - **decide** (`"request": "decide"`, at each re-observation): cameras, state and the
//!   executor's `chunk` `[H, action_dim]` → `{"stop", "prefix", "hold", "scores", "command"}`
//!   with the STOP confirmation window applied per connection (`stop` only when confirmed;
//!   `hold` steps to wait while a STOP awaits its confirmation);
//! - **score** (`"request": "score"`): as decide, only the scores, the window untouched (for
//!   harnesses that read the scores themselves, and `eval sim --remote`);
//! - `{"__ctrl__": "episode_start" | "episode_end"}` resets the connection's episode.
//!
//! A plan request with a `command` takes it instead of planning (an oracle's commands).
//!
//! A request that cannot be served is answered with a **text** frame naming the key and the
//! problem, and the connection goes on.

pub mod client;
pub mod protocol;
pub mod server;
pub mod session;

pub use client::{ClientError, PolicyClient};
pub use server::{RuntimePool, ServeOptions, serve};
pub use session::{DecisionSettings, Session};
