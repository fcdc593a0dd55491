//! The server on loopback with a bundle of fresh mini models: metadata, plan, decide, a
//! text-frame error for each bad request with the connection going on, and mutated frames
//! that never take the server down.

use std::net::TcpListener;
use std::path::Path;
use std::sync::Arc;

use burn::tensor::Device;
use proptest::prelude::*;
use rmpv::Value;
use sparkvla_data::loader::ChunkSource;
use sparkvla_data::stats::{FeatureStats, NormStats, NormStatsEntries};
use sparkvla_model::ModelPreset;
use sparkvla_model::bundle::{
    self, BUILD_REVISION, BundleContents, BundlePlanner, FORMAT_VERSION, PlannerWeights, PolicyManifest,
    SelectorWeights,
};
use sparkvla_model::runtime::PolicyRuntime;
use sparkvla_model::selector::{DecisionRule, Selector, SelectorObjective};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_serve::protocol::{byte_array, encode, float_array, map};
use sparkvla_serve::{DecisionSettings, RuntimePool, ServeOptions};
use tungstenite::{Message, WebSocket, stream::MaybeTlsStream};

type Client = WebSocket<MaybeTlsStream<std::net::TcpStream>>;

const CAMERAS: [&str; 2] = ["observation.images.agentview", "observation.images.wrist"];

fn write_policy(dir: &Path) -> ModelPreset {
    let preset =
        ModelPreset::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml"))
            .unwrap();
    let device = Device::flex();
    let planner = preset.planner_config().init(&device);
    let config = preset.selector_config();
    let selector = Selector::from_planner(&config, &planner, &device).with_lora(&config.lora);
    let tokenizer =
        CommandTokenizer::build_word_level(["open the left drawer"], preset.planner.state_bins).unwrap();
    let stats =
        |dim: usize| FeatureStats::compute(&(0..dim * 8).map(|i| (i % 5) as f32).collect::<Vec<_>>(), dim);
    let stats = NormStats {
        norm_stats: NormStatsEntries {
            state: stats(preset.state_dim),
            actions: stats(preset.action_dim),
            environment_state: None,
        },
    };
    let manifest = PolicyManifest {
        format_version: FORMAT_VERSION,
        preset: preset.name.clone(),
        objective: SelectorObjective::Unified,
        lambda_stop: Some(1.0),
        chunk: Some(ChunkSource::Recorded),
        cameras: CAMERAS.map(String::from).to_vec(),
        image_size: preset.vision.image_size,
        horizon: preset.horizon,
        state_dim: preset.state_dim,
        action_dim: preset.action_dim,
        planner_weights: PlannerWeights::Full,
        selector_weights: SelectorWeights::Trainable,
        labels_hash: bundle::fingerprint("test"),
        git_revision: BUILD_REVISION.into(),
        source_checkpoint: "fresh".into(),
        step: 0,
    };
    let contents = BundleContents {
        manifest,
        preset: &preset,
        tokenizer: &tokenizer,
        stats: &stats,
        planner: BundlePlanner::Module(&planner),
        selector: &selector,
    };
    bundle::write_bundle(dir, &contents).unwrap();
    preset
}

/// A server on a free loopback port; returns its address.
fn start(policy: &Path, max_message_bytes: usize) -> String {
    let runtime = PolicyRuntime::load(policy, &Device::flex()).unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let address = listener.local_addr().unwrap();
    let options = ServeOptions {
        decisions: DecisionSettings {
            rule: DecisionRule::StopProbability,
            threshold: 0.5,
            max_prefix: 30,
            confirmations: 2,
            unconfirmed_actions: 4,
            hold_while_unconfirmed: true,
        },
        max_message_bytes,
    };
    let pool = Arc::new(RuntimePool::new(vec![runtime]));
    std::thread::spawn(move || sparkvla_serve::serve(listener, pool, options, Arc::new(|_: &str| {})));
    format!("ws://{address}")
}

fn connect(url: &str) -> (Client, Value) {
    let (mut client, _) = tungstenite::connect(url).unwrap();
    let Message::Binary(metadata) = client.read().unwrap() else { panic!("metadata is a binary frame") };
    (client, rmpv::decode::read_value(&mut &metadata[..]).unwrap())
}

fn field<'a>(value: &'a Value, key: &str) -> &'a Value {
    let Value::Map(entries) = value else { panic!("{value} is not a map") };
    &entries.iter().find(|(k, _)| k.as_str() == Some(key)).unwrap_or_else(|| panic!("no {key} in {value}")).1
}

/// Sends `request` and returns the reply: `Ok(map)` for a binary frame, `Err(text)` for a text one.
fn ask(client: &mut Client, request: Vec<u8>) -> Result<Value, String> {
    client.send(Message::Binary(request.into())).unwrap();
    match client.read().unwrap() {
        Message::Binary(bytes) => Ok(rmpv::decode::read_value(&mut &bytes[..]).unwrap()),
        Message::Text(text) => Err(text.to_string()),
        other => panic!("unexpected {other:?}"),
    }
}

fn request(preset: &ModelPreset, kind: &str, edit: impl FnOnce(&mut Vec<(&'static str, Value)>)) -> Vec<u8> {
    let size = preset.vision.image_size;
    let image = byte_array(&vec![128; size * size * 3], &[size, size, 3]);
    let mut entries: Vec<(&'static str, Value)> = vec![
        ("request", Value::from(kind)),
        (CAMERAS[0], image.clone()),
        (CAMERAS[1], image),
        ("observation.state", float_array(&vec![0.1; preset.state_dim], &[preset.state_dim])),
    ];
    match kind {
        "plan" => entries.push(("instruction", Value::from("open the left drawer"))),
        _ => entries.push((
            "chunk",
            float_array(
                &vec![0.05; preset.horizon * preset.action_dim],
                &[preset.horizon, preset.action_dim],
            ),
        )),
    }
    edit(&mut entries);
    encode(&map(entries))
}

fn set(entries: &mut [(&'static str, Value)], key: &str, value: Value) {
    entries.iter_mut().find(|(k, _)| *k == key).unwrap().1 = value;
}

#[test]
fn a_client_plans_decides_and_is_told_what_is_wrong_without_losing_the_connection() {
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("policy");
    let preset = write_policy(&policy);
    let url = start(&policy, 1 << 20);
    let (mut client, metadata) = connect(&url);
    assert_eq!(field(&metadata, "horizon").as_u64(), Some(preset.horizon as u64));
    assert_eq!(field(field(&metadata, "server"), "confirmations").as_u64(), Some(2));

    let before = ask(&mut client, request(&preset, "decide", |_| {})).unwrap_err();
    assert!(before.contains("before any plan"), "{before}");
    let planned = ask(&mut client, request(&preset, "plan", |_| {})).unwrap();
    assert!(field(&planned, "command").is_str());
    let decided = ask(&mut client, request(&preset, "decide", |_| {})).unwrap();
    let scores = field(&decided, "scores");
    assert_eq!(field(scores, "shape").as_array().unwrap()[0].as_u64(), Some(preset.horizon as u64 + 1));

    let size = preset.vision.image_size;
    let bad: Vec<(&str, Vec<u8>)> = vec![
        ("observation.state", request(&preset, "decide", |e| e.retain(|(k, _)| *k != "observation.state"))),
        ("chunk", request(&preset, "decide", |e| set(e, "chunk", float_array(&[0.0; 7], &[1, 7])))),
        (CAMERAS[0], request(&preset, "decide", |e| set(e, CAMERAS[0], float_array(&[0.0; 3], &[1, 1, 3])))),
        (CAMERAS[1], request(&preset, "decide", |e| set(e, CAMERAS[1], byte_array(&[0; 12], &[2, 2, 3])))),
        (
            "observation.images.thermal",
            request(&preset, "decide", |e| {
                e.push((
                    "observation.images.thermal",
                    byte_array(&vec![0; size * size * 3], &[size, size, 3]),
                ))
            }),
        ),
        (
            "observation.state",
            request(&preset, "decide", |e| set(e, "observation.state", float_array(&[f32::NAN; 8], &[8]))),
        ),
        ("request", request(&preset, "dance", |_| {})),
        ("<frame>", vec![0x92, 0x01]),
    ];
    for (key, frame) in bad {
        let text = ask(&mut client, frame).unwrap_err();
        assert!(text.contains(&format!("`{key}`")), "expected an error naming {key}: {text}");
        // The connection goes on.
        ask(&mut client, request(&preset, "decide", |_| {})).unwrap();
    }
    // openpi's control frame, its value as str or as bytes, starts the episode over.
    for value in [Value::from("episode_start"), Value::Binary(b"episode_end".to_vec())] {
        let reply = ask(&mut client, encode(&map(vec![("__ctrl__", value)]))).unwrap();
        assert_eq!(field(&reply, "ok").as_bool(), Some(true));
        let after = ask(&mut client, request(&preset, "decide", |_| {})).unwrap_err();
        assert!(after.contains("before any plan"), "{after}");
        ask(&mut client, request(&preset, "plan", |_| {})).unwrap();
    }
    // A frame over the limit is refused with a text frame before the connection closes.
    let (mut small, _) = connect(&start(&policy, 1024));
    let text = ask(&mut small, request(&preset, "plan", |_| {})).unwrap_err();
    assert!(text.contains("--max-message-bytes"), "{text}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
    #[test]
    fn mutated_frames_never_take_the_server_down(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in any::<prop::sample::Index>(),
    ) {
        use std::sync::OnceLock;
        static SERVER: OnceLock<(tempfile::TempDir, ModelPreset, String)> = OnceLock::new();
        let (_, preset, url) = SERVER.get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let preset = write_policy(&dir.path().join("policy"));
            let url = start(&dir.path().join("policy"), 1 << 20);
            (dir, preset, url)
        });
        let (mut client, _) = connect(url);
        ask(&mut client, request(preset, "plan", |_| {})).unwrap();
        let mut frame = request(preset, "decide", |_| {});
        for (at, byte) in &flips {
            let i = at.index(frame.len());
            frame[i] ^= byte;
        }
        frame.truncate(cut.index(frame.len()) + 1);
        // Either answer is fine; what matters is that one comes and the next good one too.
        let _ = ask(&mut client, frame);
        let after = ask(&mut client, request(preset, "plan", |_| {}));
        prop_assert!(after.is_ok(), "{after:?}");
    }
}
