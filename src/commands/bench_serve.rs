//! `sparkvla bench serve`: decide round trips through `sparkvla serve` on loopback, one and
//! two clients at once, beside the same decision in-process.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use rmpv::Value;
use sparkvla_data::loader::CameraImage;
use sparkvla_eval::config::SuiteConfig;
use sparkvla_model::bundle::PolicyManifest;
use sparkvla_model::device::DeviceKind;
use sparkvla_model::runtime::PolicyRuntime;
use sparkvla_model::selector::AnchorCache;
use sparkvla_serve::protocol::{byte_array, encode, float_array, map};
use sparkvla_serve::{RuntimePool, ServeOptions};
use tungstenite::Message;

/// `sparkvla bench serve`.
#[derive(Debug, Args)]
pub struct ServeBench {
    /// The policy bundle.
    #[arg(long)]
    policy: PathBuf,
    /// Decide requests per client.
    #[arg(long, default_value_t = 100)]
    requests: usize,
    /// The most clients at once (each count from 1 is timed).
    #[arg(long, default_value_t = 2)]
    clients: usize,
    /// The loop's settings.
    #[arg(long, default_value = "configs/eval.toml")]
    config: PathBuf,
}

/// Runs `sparkvla bench serve`.
pub fn run(args: ServeBench) -> anyhow::Result<()> {
    if args.requests == 0 || args.clients == 0 {
        bail!("--requests and --clients must be at least 1");
    }
    let suite = SuiteConfig::load(&args.config)?;
    let device = DeviceKind::Flex.device()?;
    let load = || {
        PolicyRuntime::load(&args.policy, &device)
            .with_context(|| format!("loading {}", args.policy.display()))
    };
    let runtime = load()?;
    let manifest = runtime.manifest().clone();

    // In process: the same decision, the models called directly.
    let images = images(&manifest);
    let state = vec![0.1f32; manifest.state_dim];
    let chunk = vec![0.05f32; manifest.horizon * manifest.action_dim];
    let command = "open the left drawer";
    let source = runtime.anchor_source(&images, &state, command, &[], command)?;
    let anchor = runtime.begin_subtask(&mut AnchorCache::default(), source);
    runtime.scores(&images, &state, command, anchor.clone(), &chunk)?;
    let mut local = Vec::with_capacity(args.requests);
    for _ in 0..args.requests {
        let started = Instant::now();
        runtime.scores(&images, &state, command, anchor.clone(), &chunk)?;
        local.push(started.elapsed().as_secs_f64());
    }
    let local = Latencies::new(local);
    println!(
        "in process: decision p50 {:.2} ms, p99 {:.2} ms, {:.1} decisions/s",
        local.ms(0.5),
        local.ms(0.99),
        local.rate(1)
    );

    let mut runtimes = vec![runtime];
    for _ in 1..args.clients {
        runtimes.push(load()?);
    }
    let listener = TcpListener::bind("127.0.0.1:0")?;
    let url = format!("ws://{}", listener.local_addr()?);
    let options =
        ServeOptions { decisions: super::serve::decision_settings(&suite), max_message_bytes: 16 << 20 };
    let pool = Arc::new(RuntimePool::new(runtimes));
    std::thread::spawn(move || sparkvla_serve::serve(listener, pool, options, Arc::new(|_: &str| {})));

    let mut single = None;
    for clients in 1..=args.clients {
        let started = Instant::now();
        let handles: Vec<_> = (0..clients)
            .map(|_| {
                let (url, manifest, requests) = (url.clone(), manifest.clone(), args.requests);
                std::thread::spawn(move || client(&url, &manifest, requests))
            })
            .collect();
        let mut all = Vec::new();
        for handle in handles {
            all.extend(handle.join().map_err(|_| anyhow::anyhow!("a client thread panicked"))??);
        }
        let wall = started.elapsed().as_secs_f64();
        let served = Latencies::new(all);
        let rate = (clients * args.requests) as f64 / wall;
        let scaling = match single {
            None => {
                single = Some(rate);
                String::new()
            }
            Some(one) => format!(", {:.2}× the one-client rate", rate / one),
        };
        println!(
            "serve, {clients} client(s): decide round trip p50 {:.2} ms, p99 {:.2} ms, {rate:.1} decisions/s{scaling}; p50 overhead over in process {:+.2} ms",
            served.ms(0.5),
            served.ms(0.99),
            served.ms(0.5) - local.ms(0.5)
        );
    }
    Ok(())
}

/// One client: a plan, then `requests` timed decides (planning again after a STOP).
fn client(url: &str, manifest: &PolicyManifest, requests: usize) -> anyhow::Result<Vec<f64>> {
    let (mut socket, _) = tungstenite::connect(url)?;
    socket.read()?; // metadata
    let frame = |kind: &str| request(manifest, kind);
    let (plan, decide) = (frame("plan"), frame("decide"));
    let mut ask = |bytes: &[u8]| -> anyhow::Result<Value> {
        socket.send(Message::Binary(bytes.to_vec().into()))?;
        match socket.read()? {
            Message::Binary(reply) => Ok(rmpv::decode::read_value(&mut &reply[..])?),
            Message::Text(text) => bail!("the server refused a request: {text}"),
            other => bail!("unexpected frame {other:?}"),
        }
    };
    ask(&plan)?;
    let mut latencies = Vec::with_capacity(requests);
    for _ in 0..requests {
        let started = Instant::now();
        let reply = ask(&decide)?;
        latencies.push(started.elapsed().as_secs_f64());
        let stopped = matches!(&reply, Value::Map(m) if m.iter().any(|(k, v)| k.as_str() == Some("stop") && v.as_bool() == Some(true)));
        if stopped {
            ask(&plan)?;
        }
    }
    Ok(latencies)
}

fn images(manifest: &PolicyManifest) -> Vec<CameraImage> {
    let size = manifest.image_size as u32;
    manifest
        .cameras
        .iter()
        .map(|camera| CameraImage {
            camera: camera.clone(),
            height: size,
            width: size,
            rgb: vec![128; (size * size * 3) as usize],
        })
        .collect()
}

fn request(manifest: &PolicyManifest, kind: &str) -> Vec<u8> {
    let size = manifest.image_size;
    let mut entries = vec![("request", Value::from(kind))];
    for camera in &manifest.cameras {
        entries.push((camera.as_str(), byte_array(&vec![128; size * size * 3], &[size, size, 3])));
    }
    entries.push(("observation.state", float_array(&vec![0.1; manifest.state_dim], &[manifest.state_dim])));
    if kind == "plan" {
        entries.push(("instruction", Value::from("open the left drawer")));
    } else {
        let (h, a) = (manifest.horizon, manifest.action_dim);
        entries.push(("chunk", float_array(&vec![0.05; h * a], &[h, a])));
    }
    encode(&map(entries))
}

/// Sorted latencies in seconds.
struct Latencies(Vec<f64>);

impl Latencies {
    fn new(mut values: Vec<f64>) -> Self {
        values.sort_by(f64::total_cmp);
        Self(values)
    }

    fn ms(&self, quantile: f64) -> f64 {
        let i = ((self.0.len() as f64 * quantile) as usize).min(self.0.len() - 1);
        1000.0 * self.0[i]
    }

    /// Decisions per second of `clients` sequential streams at the mean latency.
    fn rate(&self, clients: usize) -> f64 {
        clients as f64 * self.0.len() as f64 / self.0.iter().sum::<f64>()
    }
}
