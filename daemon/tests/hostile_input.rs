//! Hostile or careless input on the wire: another node's episode, forged node ids, unknown
//! flag bits, non-finite BEGIN numbers, bad scalar names. Each is refused with a typed error
//! and leaves the daemon (and the owner's episode) serving.

mod common;

use std::time::Duration;

use common::*;
use sentinel_client::{ClientError, ConnectOptions, EpisodeSpec, Monitor};
use sentinel_core::wire::{
    CheckHeader, ControlRequest, ControlResponse, ErrorCode, Verdict, control_flags, decode_text, encode_text,
    error_code, op,
};

const B: usize = 8;
const H: usize = 6;
const K: usize = 3;
const A: usize = 2;

fn header(episode_id: u64, q: u64) -> CheckHeader {
    check_header(episode_id, q, B, H, A)
}

fn message(text: &[u8]) -> String {
    decode_text(text).unwrap().to_owned()
}

#[track_caller]
fn refused_control(r: &ControlResponse, code: u32, mentions: &str) {
    let m = message(&r.message);
    assert_eq!(r.error, code, "expected code {code}, got {}: {m}", r.error);
    assert!(m.contains(mentions), "message {m:?} should mention {mentions:?}");
}

#[track_caller]
fn refused_check(v: &Verdict, code: u32, mentions: &str) {
    let m = message(&v.message);
    assert_eq!(v.error, code, "expected code {code}, got {}: {m}", v.error);
    assert!(m.contains(mentions), "message {m:?} should mention {mentions:?}");
}

#[test]
fn checks_and_end_from_another_node_are_refused_as_not_owner() {
    let daemon = DaemonProcess::start_serving("owner", "");
    let owner = RawClient::open(&daemon.prefix);
    let intruder = RawClient::open(&daemon.prefix);
    let r = owner.control(begin_request("owned", H, K, B, A));
    assert_eq!(r.error, 0, "{}", message(&r.message));
    let id = r.episode_id;
    let data = test_batch(1, 0, B, H, A, None);

    // Checks and END from another node.
    refused_check(&intruder.check(header(id, 0), &data), error_code::NOT_OWNER, "belongs to");
    let end = ControlRequest { op: op::END, episode_id: id, success: 1, ..Default::default() };
    refused_control(&intruder.control(end), error_code::NOT_OWNER, "belongs to");
    // Claiming the owner's node id does not help: the daemon knows which node sent it.
    let mut forged = end;
    forged.set_node_id(owner.node_id());
    refused_control(&intruder.control_as_is(forged), error_code::BAD_REQUEST, "node id");
    let mut forged_bye = ControlRequest { op: op::BYE, ..Default::default() };
    forged_bye.set_node_id(owner.node_id());
    refused_control(&intruder.control_as_is(forged_bye), error_code::BAD_REQUEST, "node id");

    // The owner's episode is untouched: query 0 is next, and END works.
    let v = owner.check(header(id, 0), &data);
    assert_eq!((v.error, v.query_index), (0, 0), "{}", message(&v.message));
    refused_check(&intruder.check(header(id, 1), &data), error_code::NOT_OWNER, "belongs to");
    let v = owner.check(header(id, 1), &test_batch(1, 1, B, H, A, None));
    assert_eq!((v.error, v.query_index), (0, 1), "{}", message(&v.message));
    // An owner that states no node id (0) is still known by its real one.
    let mut unstated = end;
    unstated.set_node_id(0);
    assert_eq!(owner.control_as_is(unstated).error, 0);

    // Through the Rust client: another connection's raw check of a client episode.
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(10),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .unwrap();
    let mut episode = monitor.begin(EpisodeSpec::new("owned", H, K, B, A)).unwrap();
    refused_check(&intruder.check(header(episode.id(), 0), &data), error_code::NOT_OWNER, "belongs to");
    let end = ControlRequest { op: op::END, episode_id: episode.id(), ..Default::default() };
    refused_control(&intruder.control(end), error_code::NOT_OWNER, "belongs to");
    let v = episode.check_slice(&data, None, &[]).unwrap();
    assert_eq!(v.query_index, 0);
    episode.end(Some(true)).unwrap();
    assert_eq!(ErrorCode::from_code(error_code::NOT_OWNER).unwrap().unwrap().name(), "not_owner");
}

#[test]
fn unknown_flag_bits_are_refused() {
    let daemon = DaemonProcess::start_serving("flags", "");
    let raw = RawClient::open(&daemon.prefix);
    let r = raw.control(begin_request("flags", H, K, B, A));
    assert_eq!(r.error, 0);
    let id = r.episode_id;
    let data = test_batch(2, 0, B, H, A, None);
    for flags in [2u32, 0x8000_0000, 3] {
        let v = raw.check(CheckHeader { flags, ..header(id, 0) }, &data);
        refused_check(&v, error_code::BAD_REQUEST, "flag bits");
    }
    for (op, flags) in [(op::HELLO, 2u32), (op::HELLO, control_flags::WANTS_WAKE | 0x100), (op::STATUS, 4)] {
        let r = raw.control(ControlRequest { op, flags, ..Default::default() });
        refused_control(&r, error_code::BAD_REQUEST, "flag bits");
    }
    let r = raw.control(ControlRequest { flags: 8, ..begin_request("flags", H, K, B, A) });
    refused_control(&r, error_code::BAD_REQUEST, "flag bits");
    // The episode is intact.
    let v = raw.check(header(id, 0), &data);
    assert_eq!((v.error, v.query_index), (0, 0));
}

#[test]
fn begin_numbers_must_be_finite_and_non_negative() {
    let daemon = DaemonProcess::start_serving("floats", "");
    let raw = RawClient::open(&daemon.prefix);
    for bad in [-1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1e-9] {
        let r = raw.control(ControlRequest { time_limit_s: bad, ..begin_request("floats", H, K, B, A) });
        refused_control(&r, error_code::BAD_REQUEST, "time_limit_s");
        let r = raw.control(ControlRequest { rate_hz: bad, ..begin_request("floats", H, K, B, A) });
        refused_control(&r, error_code::BAD_REQUEST, "rate_hz");
    }
    // 0 means "not given"; positive numbers are fine.
    let r = raw.control(ControlRequest { time_limit_s: 0.0, rate_hz: 0.0, ..begin_request("floats", H, K, B, A) });
    assert_eq!(r.error, 0, "{}", message(&r.message));
    let r = raw.control(ControlRequest { time_limit_s: 12.5, rate_hz: 20.0, ..begin_request("floats", H, K, B, A) });
    assert_eq!(r.error, 0, "{}", message(&r.message));
    // The Rust client refuses them before sending.
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(10),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .unwrap();
    let mut spec = EpisodeSpec::new("floats", H, K, B, A);
    spec.rate_hz = Some(f64::INFINITY);
    assert!(matches!(monitor.begin(spec.clone()), Err(ClientError::InvalidInput(m)) if m.contains("rate_hz")));
    spec.rate_hz = None;
    spec.time_limit_s = Some(-1.0);
    assert!(matches!(monitor.begin(spec), Err(ClientError::InvalidInput(m)) if m.contains("time_limit_s")));
}

#[test]
fn scalar_names_are_validated_like_task_names() {
    let daemon = DaemonProcess::start_serving("scalars", "");
    let raw = RawClient::open(&daemon.prefix);
    let with_scalars = |names: &str, count: u32| {
        let mut r = ControlRequest { scalar_count: count, ..begin_request("scalars", H, K, B, A) };
        encode_text(&mut r.scalar_names, names);
        raw.control(r)
    };
    for (names, count, mentions) in [
        ("../x", 1, "\"../x\""),
        (".hidden", 1, "\".hidden\""),
        ("a/b", 1, "\"a/b\""),
        ("sp ace", 1, "\"sp ace\""),
        ("a,,b", 3, "\"\""),
        ("loss,loss", 2, "given twice"),
    ] {
        refused_control(&with_scalars(names, count), error_code::BAD_REQUEST, mentions);
    }
    let r = with_scalars("ddpm_loss,entropy-2,v.1", 3);
    assert_eq!(r.error, 0, "{}", message(&r.message));
    // The Rust client refuses them before sending.
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(10),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .unwrap();
    for names in [vec!["../x"], vec!["a", "a"], vec![".x"]] {
        let mut spec = EpisodeSpec::new("scalars", H, K, B, A);
        spec.scalars = names.iter().map(|s| s.to_string()).collect();
        assert!(matches!(monitor.begin(spec), Err(ClientError::InvalidInput(_))), "{names:?}");
    }
}

#[test]
fn a_nul_or_control_character_in_a_text_field_is_refused_not_truncated() {
    let daemon = DaemonProcess::start_serving("nul-names", "");
    let raw = RawClient::open(&daemon.prefix);
    // Written byte for byte: encode_text would stop at nothing, the field is the attack.
    let put = |field: &mut [u8], bytes: &[u8]| {
        field.fill(0);
        field[..bytes.len()].copy_from_slice(bytes);
    };
    let cases: [(&str, &[u8], &str); 6] = [
        ("task", b"AUDITESC7\0/../../x", "task: a NUL byte at offset 9"),
        ("task", b"tab\tname", "task: control character U+0009"),
        ("task", b"bell\x07", "task: control character U+0007"),
        ("scalar_names", b"loss\0,x", "scalar_names: a NUL byte"),
        ("scalar_names", b"lo\x1bss", "scalar_names: control character U+001B"),
        ("description", b"push\0hidden", "description: a NUL byte"),
    ];
    for (field, bytes, mentions) in cases {
        let mut r = ControlRequest { scalar_count: 1, ..begin_request("nulnames", H, K, B, A) };
        match field {
            "task" => put(&mut r.task, bytes),
            "scalar_names" => put(&mut r.scalar_names, bytes),
            _ => put(&mut r.description, bytes),
        }
        refused_control(&raw.control(r), error_code::BAD_REQUEST, mentions);
    }
    let mut description = ControlRequest { scalar_count: 1, ..begin_request("nulnames", H, K, B, A) };
    put(&mut description.description, b"push the T\n\tinto its outline, then stop");
    let r = raw.control(description);
    assert_eq!(r.error, 0, "a description may hold lines and tabs: {}", message(&r.message));
    // Nothing was recorded under a cut name.
    assert!(!daemon.recordings().join("AUDITESC7").exists());
}

#[test]
fn the_rust_client_refuses_a_nul_in_the_task_name_before_sending() {
    let daemon = DaemonProcess::start_serving("nul-client", "");
    let monitor = Monitor::connect(ConnectOptions {
        timeout: Duration::from_secs(10),
        ..ConnectOptions::with_prefix(&daemon.prefix)
    })
    .unwrap();
    for task in ["AUDITESC7\0/../../x", "tab\there"] {
        let err = monitor.begin(EpisodeSpec::new(task, H, K, B, A)).err();
        assert!(matches!(&err, Some(ClientError::InvalidInput(m)) if m.contains("task")), "{task:?}: {err:?}");
    }
    let mut spec = EpisodeSpec::new("nulclient", H, K, B, A);
    spec.description = "line one\nline two\0hidden".into();
    assert!(matches!(monitor.begin(spec), Err(ClientError::InvalidInput(_))));
}
