//! What the daemon's control loop pays for the VLM: `frame` + `tick` + `status` per policy query,
//! with the VLM off (no monitor), idle (nothing due), and with a request hanging at the server.

use std::hint::black_box;
use std::io::Read;
use std::net::TcpListener;
use std::sync::Arc;

use criterion::{Criterion, criterion_group, criterion_main};
use sentinel_vlm::{ApiKey, EpisodeInfo, Frame, ReferenceFrames, VlmConfig, VlmMonitor};

/// A server that accepts connections and never answers: every request hangs until its timeout.
fn hanging_server() -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for mut stream in listener.incoming().flatten() {
            let mut buf = [0u8; 4096];
            let _ = stream.read(&mut buf);
            held.push(stream);
        }
    });
    format!("http://{addr}/v1")
}

fn monitor(base_url: &str, schedule: &str) -> VlmMonitor {
    let text = format!(
        "[provider]\nkind = \"openai\"\nmodel = \"gpt-4o\"\nbase_url = \"{base_url}\"\napi_key_env = \"UNUSED\"\n\
         [retry]\ntimeout_s = 3600\nretries = 0\n[task]\nschedule = {schedule}\ncalls_per_episode = 1000000\n"
    );
    VlmMonitor::start_with_key(VlmConfig::from_toml_str(&text).unwrap(), Some(ApiKey::new("bench"))).unwrap()
}

fn info() -> EpisodeInfo {
    EpisodeInfo {
        task: "pusht".into(),
        description: "push the T-shaped block onto the target".into(),
        time_limit_s: 1e9,
        rate_hz: 10.0,
        k: 8,
        references: Arc::new(ReferenceFrames::default()),
    }
}

fn hot_path(c: &mut Criterion) {
    // A 96 x 96 camera frame, allocated once: the daemon hands over a shared buffer.
    let frame = Frame::new(96, 96, vec![128u8; 96 * 96 * 3]).unwrap();
    let url = hanging_server();
    let mut group = c.benchmark_group("vlm_per_query");

    group.bench_function("off", |b| {
        let mut step = 0i64;
        b.iter(|| {
            step += 1;
            black_box((step, frame.clone()));
        })
    });

    let idle = monitor(&url, "{ fractions = [1.0] }");
    let episode = idle.begin(info()).unwrap();
    let mut step = 0i64;
    group.bench_function("idle", |b| {
        b.iter(|| {
            step += 1;
            episode.frame(step, frame.clone()).unwrap();
            episode.tick(step);
            black_box(episode.status());
        })
    });

    let hanging = monitor(&url, "\"every_query\"");
    let episode = hanging.begin(info()).unwrap();
    episode.frame(0, frame.clone()).unwrap();
    assert!(episode.tick(0), "the first query starts and then hangs");
    let mut step = 0i64;
    group.bench_function("request_hanging", |b| {
        b.iter(|| {
            step += 1;
            episode.frame(step, frame.clone()).unwrap();
            episode.tick(step);
            black_box(episode.status());
        })
    });
    group.finish();
}

criterion_group!(benches, hot_path);
criterion_main!(benches);
