//! `sentinel status` against a prefix no daemon serves: one clean line, no internal names.

use std::process::Command;

#[test]
fn a_prefix_nobody_serves_is_one_clean_line() {
    let prefix = format!("nobody-{}", std::process::id());
    let out = Command::new(env!("CARGO_BIN_EXE_sentinel"))
        .args(["status", "--prefix", &prefix, "--timeout-ms", "500"])
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains(&format!("no sentineld serves prefix \"{prefix}\"")), "{err}");
    // iceoryx2's variant name (`DoesNotExist`) is not the user's business.
    assert!(!err.contains("DoesNotExist") && !err.contains("OpenError"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
}
