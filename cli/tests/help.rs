//! Every subcommand's `--help` shows its real options (none is a pass-through `[REST]...`).

use std::process::Command;

fn help(subcommand: &str) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_sentinel")).args([subcommand, "--help"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn subcommand_help_lists_the_real_options() {
    let cases: &[(&str, &[&str])] = &[
        ("score", &["--json", "--task"]),
        ("calibrate", &["--delta", "--quantile", "--threshold", "--out"]),
        ("evaluate", &["--calibration", "--plots"]),
        ("status", &["--prefix", "--json"]),
        ("vlm", &["--at", "--config", "--references"]),
        #[cfg(feature = "demo")]
        ("demo", &["--quick", "--batch", "--delta", "--vlm", "--weights"]),
        #[cfg(feature = "demo")]
        ("budget", &["--from", "--batches", "--delta", "--timed-queries"]),
    ];
    for (subcommand, options) in cases {
        let text = help(subcommand);
        assert!(!text.contains("[REST]"), "sentinel {subcommand} --help:\n{text}");
        for option in *options {
            assert!(text.contains(option), "sentinel {subcommand} --help lacks {option}:\n{text}");
        }
    }
}
