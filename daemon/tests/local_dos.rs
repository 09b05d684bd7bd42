//! No local denial of service: in a private mount namespace (its own `/dev/shm` and `/tmp`),
//! user `nobody` plants files where iceoryx2 and the daemon would put theirs, then attacks what
//! the daemon created; the daemon (an unprivileged user) starts, serves, keeps serving and
//! restarts. Needs root (mount namespaces, other users); skipped with the reason otherwise.

mod common;

use std::fs;
use std::io::Write;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use common::*;
use sentinel_client::{ConnectOptions, EpisodeSpec, Monitor};

/// The daemon's (and its clients') user: an unprivileged uid with no passwd entry needed.
const SERVICE_UID: u32 = 4242;
/// The attacker.
const NOBODY: u32 = 65534;
/// Set (to the outer process's mount namespace) for the scenario run inside the namespace.
const INNER_ENV: &str = "SENTINEL_LOCAL_DOS_OUTER_NS";
/// Role of a helper process: `client`, `attack`, `nobody-client`.
const ROLE_ENV: &str = "SENTINEL_LOCAL_DOS_ROLE";
const RUNTIME: &str = "/tmp/run/sentinel";
const BIN: &str = "/tmp/local-dos-bin";

fn mount_namespace() -> String {
    fs::read_link("/proc/self/ns/mnt").map(|p| p.display().to_string()).unwrap_or_default()
}

fn euid() -> u32 {
    // SAFETY: no preconditions.
    unsafe { libc::geteuid() }
}

#[test]
fn a_local_user_cannot_block_the_daemon_or_its_clients() {
    if euid() != 0 {
        println!("skipped: needs root (a private mount namespace, other users); run the tests as root (CI does)");
        return;
    }
    let outer = mount_namespace();
    let mut command = Command::new(std::env::current_exe().unwrap());
    command
        .args(["--ignored", "--exact", "scenario_in_private_namespace", "--nocapture", "--test-threads=1"])
        .env(INNER_ENV, &outer)
        .env("SENTINELD_UNDER_TEST", env!("CARGO_BIN_EXE_sentineld"));
    // SAFETY: unshare and mount are async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        command.pre_exec(|| {
            if libc::unshare(libc::CLONE_NEWNS) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // Nothing mounted inside leaks to the host.
            let none = c"none".as_ptr();
            if libc::mount(none, c"/".as_ptr(), std::ptr::null(), libc::MS_REC | libc::MS_PRIVATE, std::ptr::null())
                != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let output = match command.output() {
        Ok(o) => o,
        Err(e) => {
            println!("skipped: cannot enter a private mount namespace ({e}); needs CAP_SYS_ADMIN");
            return;
        }
    };
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    println!("{stdout}");
    if let Some(reason) = stdout.lines().find_map(|l| l.strip_prefix("SKIP: ")) {
        println!("skipped: {reason}");
        return;
    }
    assert!(output.status.success() && stdout.contains("LOCAL_DOS_OK"), "scenario failed:\n{stdout}\n{stderr}");
}

/// Runs `command` as `uid` (and gid `uid`); std drops root's supplementary groups.
fn as_user(command: &mut Command, uid: u32) -> &mut Command {
    command.uid(uid).gid(uid)
}

fn mount_tmpfs(target: &str) {
    let target_c = std::ffi::CString::new(target).unwrap();
    // SAFETY: plain mount(2) with valid C strings.
    let rc = unsafe {
        libc::mount(c"tmpfs".as_ptr(), target_c.as_ptr(), c"tmpfs".as_ptr(), 0, c"mode=1777".as_ptr().cast())
    };
    assert_eq!(rc, 0, "mount tmpfs on {target}: {}", std::io::Error::last_os_error());
}

/// A helper process (this binary, role `role`) as `uid`.
fn helper(role: &str, uid: u32, prefix: &str, runtime: Option<&str>) -> std::process::Output {
    let exe = Path::new(BIN).join("tests");
    let mut command = Command::new(exe);
    command
        .args(["--ignored", "--exact", "local_dos_helper", "--nocapture", "--test-threads=1"])
        .env(ROLE_ENV, role)
        .env("SENTINEL_LOCAL_DOS_PREFIX", prefix)
        .env_remove("SENTINEL_RUNTIME_DIR")
        .current_dir("/");
    if let Some(dir) = runtime {
        command.env("SENTINEL_RUNTIME_DIR", dir);
    }
    as_user(&mut command, uid).output().expect("helper runs")
}

fn start_daemon(config: &Path, log: &Path) -> Child {
    let log = fs::OpenOptions::new().create(true).append(true).open(log).unwrap();
    let mut command = Command::new(Path::new(BIN).join("sentineld"));
    command
        .arg("--config")
        .arg(config)
        .env_remove("SENTINEL_RUNTIME_DIR")
        .current_dir("/")
        .stdout(Stdio::null())
        .stderr(log);
    as_user(&mut command, SERVICE_UID).spawn().expect("sentineld starts")
}

fn stop(child: &mut Child) {
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let _ = child.wait();
}

/// Every file under `dir` (recursively) owned by `uid` that group or others may write.
fn writable_by_others(dir: &Path, uid: u32, found: &mut Vec<String>) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        let Ok(meta) = fs::symlink_metadata(&path) else { continue };
        if meta.uid() == uid && meta.mode() & 0o022 != 0 && !meta.file_type().is_symlink() {
            found.push(format!("{} ({:o})", path.display(), meta.mode() & 0o7777));
        }
        if meta.is_dir() {
            writable_by_others(&path, uid, found);
        }
    }
}

fn expect_client_ok(prefix: &str, what: &str) {
    let out = helper("client", SERVICE_UID, prefix, Some(RUNTIME));
    let text = String::from_utf8_lossy(&out.stdout);
    let daemon_log = fs::read_to_string("/tmp/local-dos/sentineld.log").unwrap_or_default();
    assert!(
        text.contains("CLIENT_OK"),
        "{what}: the client failed:\n{text}\n{}\ndaemon log:\n{daemon_log}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The scenario, inside the private mount namespace (run by the test above).
#[test]
#[ignore = "run inside a private mount namespace by a_local_user_cannot_block_the_daemon_or_its_clients"]
fn scenario_in_private_namespace() {
    let Ok(outer) = std::env::var(INNER_ENV) else { return };
    // Never mount over the host's /dev/shm and /tmp.
    assert_ne!(mount_namespace(), outer, "not in a private mount namespace");
    // Read the binaries first: the checkout (and so target/) may itself live under /tmp, which
    // the private tmpfs below hides.
    let daemon_bin = fs::read(std::env::var("SENTINELD_UNDER_TEST").unwrap()).unwrap();
    let test_bin = fs::read("/proc/self/exe").unwrap();
    mount_tmpfs("/dev/shm");
    mount_tmpfs("/tmp");
    fs::create_dir_all(BIN).unwrap();
    fs::set_permissions(BIN, fs::Permissions::from_mode(0o755)).unwrap();
    for (name, bytes) in [("sentineld", &daemon_bin), ("tests", &test_bin)] {
        let path = Path::new(BIN).join(name);
        fs::write(&path, bytes).unwrap();
        fs::set_permissions(&path, fs::Permissions::from_mode(0o755)).unwrap();
    }
    let work = PathBuf::from("/tmp/local-dos");
    fs::create_dir_all(&work).unwrap();
    fs::set_permissions(&work, fs::Permissions::from_mode(0o755)).unwrap();
    let log = work.join("sentineld.log");
    let read_log = || fs::read_to_string(&log).unwrap_or_default();

    // The runtime directory, as systemd's RuntimeDirectory= makes it (root creates, chowns).
    fs::create_dir_all("/tmp/run").unwrap();
    fs::set_permissions("/tmp/run", fs::Permissions::from_mode(0o755)).unwrap();
    fs::create_dir(RUNTIME).unwrap();
    std::os::unix::fs::chown(RUNTIME, Some(SERVICE_UID), Some(SERVICE_UID)).unwrap();
    fs::set_permissions(RUNTIME, fs::Permissions::from_mode(0o750)).unwrap();
    // A previous run's client file names a prefix whose management segment nobody will plant.
    let planted_prefix = "sntl_0000000000aa_";
    let old = format!("[global]\nroot-path = \"{RUNTIME}/iceoryx2/\"\nprefix = \"{planted_prefix}\"\n");
    let old_file = Path::new(RUNTIME).join("iceoryx2.toml");
    fs::write(&old_file, old).unwrap();
    std::os::unix::fs::chown(&old_file, Some(SERVICE_UID), Some(SERVICE_UID)).unwrap();

    // 1. nobody plants: /tmp/iceoryx2, iceoryx2's default management segment, the planted prefix's.
    let out = helper("plant", NOBODY, planted_prefix, None);
    let planted = String::from_utf8_lossy(&out.stdout);
    assert!(planted.contains("PLANTED"), "{planted}\n{}", String::from_utf8_lossy(&out.stderr));

    // 2. The daemon starts anyway (a fresh prefix) and serves.
    let prefix = unique_prefix("local-dos");
    let config = work.join("sentineld.toml");
    let mut text = sentinel_launcher::DaemonConfig::new(prefix.clone());
    text.service.tick_ms = Some(20);
    text.service.liveness_ms = Some(100);
    text.service.runtime_dir = Some(RUNTIME.into());
    text.tasks.dir = Some(PathBuf::new());
    text.tasks.calibration_dir = Some(PathBuf::new());
    text.log.filter = Some("sentineld=debug".into());
    fs::write(&config, text.to_toml().unwrap()).unwrap();
    fs::set_permissions(&config, fs::Permissions::from_mode(0o644)).unwrap();
    let mut daemon = start_daemon(&config, &log);
    expect_client_ok(&prefix, "after nobody planted files");
    assert!(read_log().contains("iceoryx2 prefix not reused"), "{}", read_log());

    // 3. Nothing the daemon or its clients created is writable by anyone else.
    let mut loose = Vec::new();
    writable_by_others(Path::new("/dev/shm"), SERVICE_UID, &mut loose);
    writable_by_others(Path::new(RUNTIME), SERVICE_UID, &mut loose);
    assert!(loose.is_empty(), "files of the daemon's user writable by others: {loose:?}");

    // 4. nobody attacks: zero every file it can open under /dev/shm, write into the runtime
    //    directory, connect. Nothing of the daemon's user may be writable or readable.
    let out = helper("attack", NOBODY, &prefix, None);
    let attack = String::from_utf8_lossy(&out.stdout);
    assert!(attack.contains("ATTACKED"), "{attack}\n{}", String::from_utf8_lossy(&out.stderr));
    let harmful: Vec<&str> = attack.lines().filter(|l| l.starts_with("HARM ")).collect();
    assert!(harmful.is_empty(), "nobody could: {harmful:?}");
    let out = helper("nobody-client", NOBODY, &prefix, Some(RUNTIME));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("REFUSED"), "nobody connected:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));

    // 5. Clients still work; the daemon restarts and serves.
    expect_client_ok(&prefix, "after the attack");
    stop(&mut daemon);
    let mut daemon = start_daemon(&config, &log);
    expect_client_ok(&prefix, "after a restart");
    stop(&mut daemon);

    // 6. A management segment zeroed anyway (by a descriptor opened in the moment before the
    //    daemon restricted it): the restarted daemon moves to a fresh prefix and serves.
    let zeroed: Vec<PathBuf> = fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let meta = fs::metadata(p).unwrap();
            meta.uid() == SERVICE_UID && p.to_string_lossy().ends_with(".global_mgmt")
        })
        .collect();
    assert_eq!(zeroed.len(), 1, "{zeroed:?}");
    assert!(zero(&zeroed[0]));
    let mut daemon = start_daemon(&config, &log);
    expect_client_ok(&prefix, "after the management segment was zeroed");
    stop(&mut daemon);
    assert!(read_log().contains("moving to a fresh prefix"), "{}", read_log());

    // 7. A runtime directory nobody made is refused at start, with the reason.
    let theirs = "/tmp/nobody-made";
    let out = helper("mkdir", NOBODY, theirs, None);
    assert!(String::from_utf8_lossy(&out.stdout).contains("MADE"));
    let bad = work.join("bad.toml");
    fs::write(&bad, fs::read_to_string(&config).unwrap().replace(RUNTIME, theirs)).unwrap();
    fs::set_permissions(&bad, fs::Permissions::from_mode(0o644)).unwrap();
    let bad_log = work.join("bad.log");
    let mut refused = start_daemon(&bad, &bad_log);
    let status = refused.wait().unwrap();
    let text = fs::read_to_string(&bad_log).unwrap_or_default();
    assert!(!status.success() && text.contains("owned by uid 65534"), "{status}: {text}");

    println!("daemon log:\n{}", read_log());
    println!("LOCAL_DOS_OK");
}

/// Zeroes the first bytes of `path` if it can be opened for writing.
fn zero(path: &Path) -> bool {
    match fs::OpenOptions::new().write(true).open(path) {
        Ok(mut f) => f.write_all(&[0u8; 64]).is_ok(),
        Err(_) => false,
    }
}

/// The helper processes' roles.
#[test]
#[ignore = "run as a helper process by scenario_in_private_namespace"]
fn local_dos_helper() {
    let Ok(role) = std::env::var(ROLE_ENV) else { return };
    let arg = std::env::var("SENTINEL_LOCAL_DOS_PREFIX").unwrap();
    match role.as_str() {
        "plant" => {
            fs::create_dir_all("/tmp/iceoryx2/nodes").unwrap();
            fs::set_permissions("/tmp/iceoryx2", fs::Permissions::from_mode(0o700)).unwrap();
            // iceoryx2 0.10.0 names it <prefix><hash of its type name>_node.0_10_0.global_mgmt.
            let segment = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt";
            for name in [format!("iox2_{segment}"), format!("{arg}{segment}")] {
                let path = Path::new("/dev/shm").join(name);
                fs::write(&path, [0u8; 4096]).unwrap();
                fs::set_permissions(&path, fs::Permissions::from_mode(0o666)).unwrap();
            }
            println!("PLANTED");
        }
        "attack" => {
            let me = euid();
            for entry in fs::read_dir("/dev/shm").unwrap().flatten() {
                let path = entry.path();
                let owner = fs::symlink_metadata(&path).map(|m| m.uid()).unwrap_or(me);
                if owner != me && zero(&path) {
                    println!("HARM zeroed {}", path.display());
                }
                if owner != me && fs::remove_file(&path).is_ok() {
                    println!("HARM removed {}", path.display());
                }
            }
            if fs::read_dir(RUNTIME).is_ok() {
                println!("HARM listed {RUNTIME}");
            }
            for target in ["iceoryx2.toml", "iceoryx2/x", "x"] {
                let path = Path::new(RUNTIME).join(target);
                if fs::write(&path, b"x").is_ok() || zero(&path) {
                    println!("HARM wrote {}", path.display());
                }
            }
            if fs::read_to_string(Path::new(RUNTIME).join("iceoryx2.toml")).is_ok() {
                println!("HARM read {RUNTIME}/iceoryx2.toml");
            }
            println!("ATTACKED");
        }
        "nobody-client" => {
            let options = ConnectOptions { timeout: Duration::from_secs(2), ..ConnectOptions::with_prefix(&arg) };
            match Monitor::connect(options) {
                Ok(_) => println!("CONNECTED"),
                Err(e) => println!("REFUSED {e}"),
            }
        }
        "client" => {
            let options = ConnectOptions { timeout: Duration::from_secs(10), ..ConnectOptions::with_prefix(&arg) };
            let monitor = Monitor::connect(options).expect("connects");
            let (b, h, k, a) = (8, 8, 4, 2);
            let mut episode = monitor.begin(EpisodeSpec::new("dos", h, k, b, a)).expect("begin");
            for q in 0..3 {
                let mut buffer = episode.loan(false).unwrap();
                buffer.batch_mut().copy_from_slice(&test_batch(3, q, b, h, a, None));
                episode.check(buffer).expect("check");
            }
            episode.end(Some(true)).expect("end");
            println!("CLIENT_OK");
        }
        "mkdir" => {
            fs::create_dir(&arg).unwrap();
            fs::set_permissions(&arg, fs::Permissions::from_mode(0o755)).unwrap();
            println!("MADE");
        }
        other => panic!("unknown role {other}"),
    }
}
