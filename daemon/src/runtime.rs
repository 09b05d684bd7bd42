//! The daemon's iceoryx2 domain: iceoryx2's own (shared by every iceoryx2 program of the
//! machine) or, with `service.runtime_dir` (or `$SENTINEL_RUNTIME_DIR`), a private one that no
//! other local user can block.
//!
//! A private domain is a directory owned by the daemon's user and writable by nobody else
//! (systemd's `RuntimeDirectory=`, mode 0750). It holds:
//!
//! - `iceoryx2/`: iceoryx2's root path (node and service files, event sockets), 0750;
//! - `iceoryx2.toml`: the iceoryx2 configuration clients load (`global.root-path` and
//!   `global.prefix`), 0640, rewritten at every start.
//!
//! The shared-memory files in `/dev/shm` cannot live in a private directory; they carry a
//! random prefix of this domain (`sntl_<12 hex digits>_`), kept across restarts in
//! `iceoryx2.toml`. iceoryx2 creates every one of them owner-only (0600) except the global
//! management segment (`<prefix><type hash>_node.<version>.global_mgmt`), which it makes 0666
//! (with `fchmod`, which no umask restricts) so that any user's nodes can use it. So that it is
//! never open to others, not even for a moment, the daemon creates that segment itself before
//! its node, owner-only from the first instant (`O_CREAT | O_EXCL`, mode 0600) and initialised
//! as iceoryx2 0.10 initialises it; iceoryx2 then opens it instead of creating it. After the
//! node is created the daemon checks that iceoryx2 used exactly that file (else, an iceoryx2
//! whose layout differs, it restricts the one iceoryx2 made to 0600 and warns).
//! When a file of the prefix is owned by another user (planted before the daemon started), or
//! the daemon's node cannot be created in the domain (a segment made unusable), the daemon
//! moves to a fresh prefix instead of failing.

use std::fs;
use std::io::{self, Read, Write};
use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

use iceoryx2::prelude::{
    Config, FileName, Node, NodeBuilder, NodeName, Path as IoxPath, SemanticString, SignalHandlingMode, ipc,
};

use crate::config::ServiceConfig;

/// The environment variable naming the runtime directory, read by the daemon (when
/// `service.runtime_dir` is empty) and by the clients.
pub const RUNTIME_DIR_ENV: &str = "SENTINEL_RUNTIME_DIR";
/// The file of the runtime directory that holds the iceoryx2 configuration of the clients.
pub const CLIENT_CONFIG_FILE: &str = "iceoryx2.toml";
/// The folder of the runtime directory that is iceoryx2's root path.
pub const ICEORYX2_ROOT_DIR: &str = "iceoryx2";
/// Where POSIX shared memory lives on Linux.
const SHM_DIR: &str = "/dev/shm";
/// The type name iceoryx2 0.10 hashes into its global management segment's name
/// (`iceoryx2::node::global_management_segment::State`, `#[repr(C)] { node_counter: AtomicU32 }`).
const GLOBAL_STATE_TYPE: &str = "iceoryx2::node::global_management_segment::State";
/// iceoryx2's version as its segments store it (`PackageVersion::to_u64`: major << 32 |
/// minor << 16 | patch), 0.10.0.
const ICEORYX2_VERSION: u64 = 10 << 16;
/// The start of every prefix the daemon picks.
const PREFIX_START: &str = "sntl_";

/// Why the iceoryx2 domain could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The runtime directory exists but could be used by another user.
    #[error("runtime directory {path}: {reason}")]
    Unsafe {
        /// The directory (or the file in it).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A file operation failed.
    #[error("runtime directory {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: io::Error,
    },
    /// iceoryx2 refused a setting or the node.
    #[error("iceoryx2: {0}")]
    Iceoryx2(String),
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> RuntimeError + '_ {
    move |source| RuntimeError::Io { path: path.to_owned(), source }
}

/// The daemon's iceoryx2 domain.
#[derive(Debug, Clone)]
pub struct Runtime {
    dir: Option<PathBuf>,
    config: Config,
}

/// The runtime directory `service` asks for: `runtime_dir`, else `$SENTINEL_RUNTIME_DIR`,
/// else none (iceoryx2's own domain).
pub fn runtime_dir_of(service: &ServiceConfig) -> Option<PathBuf> {
    if !service.runtime_dir.as_os_str().is_empty() {
        return Some(service.runtime_dir.clone());
    }
    std::env::var_os(RUNTIME_DIR_ENV).filter(|v| !v.is_empty()).map(PathBuf::from)
}

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() }
}

/// Refuses a directory or file another user could replace or write.
fn check_owned(path: &Path, meta: &fs::Metadata, what: &str) -> Result<(), RuntimeError> {
    let unsafe_err = |reason: String| Err(RuntimeError::Unsafe { path: path.to_owned(), reason });
    if meta.file_type().is_symlink() {
        return unsafe_err(format!("{what} is a symbolic link"));
    }
    if meta.uid() != euid() {
        return unsafe_err(format!(
            "{what} is owned by uid {}, not by this daemon's user (uid {}): remove it, or create it as \
             the daemon's user (systemd: RuntimeDirectory=)",
            meta.uid(),
            euid()
        ));
    }
    if meta.mode() & 0o022 != 0 {
        return unsafe_err(format!(
            "{what} has mode {:o}: it must not be writable by group or others",
            meta.mode() & 0o7777
        ));
    }
    Ok(())
}

/// Creates `path` (0750) or checks the existing directory.
fn ensure_private_dir(path: &Path) -> Result<(), RuntimeError> {
    match fs::symlink_metadata(path) {
        Ok(meta) => {
            if !meta.is_dir() && !meta.file_type().is_symlink() {
                return Err(RuntimeError::Unsafe { path: path.to_owned(), reason: "is not a directory".into() });
            }
            check_owned(path, &meta, "the directory")
        }
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            fs::DirBuilder::new().mode(0o750).create(path).map_err(io_err(path))?;
            // The umask may have taken bits away; never add any beyond 0750.
            fs::set_permissions(path, fs::Permissions::from_mode(0o750)).map_err(io_err(path))
        }
        Err(e) => Err(io_err(path)(e)),
    }
}

/// The files of `/dev/shm` whose names start with `prefix`, with their metadata.
fn shm_files(prefix: &str) -> Vec<(PathBuf, fs::Metadata)> {
    let Ok(entries) = fs::read_dir(SHM_DIR) else { return Vec::new() };
    entries
        .flatten()
        .filter(|e| e.file_name().to_str().is_some_and(|n| n.starts_with(prefix)))
        .filter_map(|e| fs::symlink_metadata(e.path()).ok().map(|m| (e.path(), m)))
        .collect()
}

/// Whether `path` is a global management segment (`<prefix><type hash>_node.<version>.global_mgmt`).
fn is_global_segment(path: &Path) -> bool {
    path.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with(".global_mgmt"))
}

/// Whether `prefix` is one the daemon picks (so it is a valid iceoryx2 file-name prefix).
fn is_own_prefix(prefix: &str) -> bool {
    prefix
        .strip_prefix(PREFIX_START)
        .and_then(|r| r.strip_suffix('_'))
        .is_some_and(|hex| hex.len() == 12 && hex.bytes().all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase()))
}

/// A fresh random prefix.
fn new_prefix() -> String {
    let mut bytes = [0u8; 6];
    let random = fs::File::open("/dev/urandom").and_then(|mut f| f.read_exact(&mut bytes));
    if random.is_err() {
        // No /dev/urandom: the time and pid still make the name hard to plant in advance.
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let mixed = (t as u64) ^ ((std::process::id() as u64) << 32) ^ ((t >> 64) as u64);
        bytes.copy_from_slice(&mixed.to_le_bytes()[..6]);
    }
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    format!("{PREFIX_START}{hex}_")
}

/// The prefix recorded in an earlier `iceoryx2.toml` of this directory, if it is ours.
fn previous_prefix(file: &Path) -> Option<String> {
    let meta = fs::symlink_metadata(file).ok()?;
    if !meta.is_file() || check_owned(file, &meta, "the file").is_err() {
        return None;
    }
    let text = fs::read_to_string(file).ok()?;
    let table: toml::Table = text.parse().ok()?;
    let prefix = table.get("global")?.get("prefix")?.as_str()?.to_owned();
    is_own_prefix(&prefix).then_some(prefix)
}

/// Why a prefix cannot be (re)used: a file of it in `/dev/shm` that another user owns (planted).
fn foreign_segment(prefix: &str) -> Option<String> {
    shm_files(prefix)
        .into_iter()
        .find(|(_, meta)| meta.uid() != euid())
        .map(|(path, meta)| format!("{} is owned by uid {} (not this daemon's user)", path.display(), meta.uid()))
}

/// Removes what this daemon's user left of an abandoned prefix: its files in `/dev/shm`, and
/// iceoryx2's root (shared by the prefixes of the runtime directory; recreated 0750), so that
/// nothing of the old domain is listed or leaks memory.
fn abandon(root: &Path, prefix: &str) {
    let mut removed = 0;
    for (path, meta) in shm_files(prefix) {
        if meta.uid() == euid() && fs::remove_file(&path).is_ok() {
            removed += 1;
        }
    }
    let root_reset = fs::remove_dir_all(root).is_ok() && ensure_private_dir(root).is_ok();
    tracing::info!(prefix, removed, root_reset, "abandoned iceoryx2 prefix cleaned up");
}

/// The file name in `/dev/shm` of the global management segment of `config`'s domain, as
/// iceoryx2 0.10 names it: `<prefix><sha1 of the state type>_node.<major>_<minor>_<patch><global_mgmt_suffix>`.
fn global_segment_name(config: &Config) -> String {
    use iceoryx2_cal::hash::Hash;
    let hash: String = iceoryx2_cal::hash::sha1::Sha1::new(GLOBAL_STATE_TYPE.as_bytes()).value().into();
    let v = ICEORYX2_VERSION;
    format!(
        "{}{hash}_node.{}_{}_{}{}",
        config.global.prefix,
        v >> 32,
        (v >> 16) & 0xffff,
        v & 0xffff,
        config.global.node.global_mgmt_suffix
    )
}

/// Creates the global management segment of `config`'s domain owner-only (0600) from the
/// first instant, initialised as iceoryx2 0.10 does (its version, then a node counter of 0),
/// unless it already exists (a restart in the same prefix: then it is restricted to 0600).
/// Returns its path.
fn precreate_global_segment(config: &Config) -> Result<PathBuf, RuntimeError> {
    let path = Path::new(SHM_DIR).join(global_segment_name(config));
    let created = fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .mode(0o600)
        .custom_flags(libc::O_NOFOLLOW)
        .open(&path);
    match created {
        Ok(mut file) => {
            // `Data<State>`: version (u64), node_counter (u32), padding to 16 bytes.
            let mut data = [0u8; 16];
            data[..8].copy_from_slice(&ICEORYX2_VERSION.to_ne_bytes());
            file.write_all(&data).and_then(|()| file.sync_all()).map_err(io_err(&path))?;
            Ok(path)
        }
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
            let meta = fs::symlink_metadata(&path).map_err(io_err(&path))?;
            if !meta.is_file() || meta.uid() != euid() {
                return Err(RuntimeError::Unsafe {
                    path,
                    reason: format!("exists and is not a file of this daemon's user (uid {})", meta.uid()),
                });
            }
            fs::set_permissions(&path, fs::Permissions::from_mode(0o600)).map_err(io_err(&path))?;
            Ok(path)
        }
        Err(e) => Err(io_err(&path)(e)),
    }
}

impl Runtime {
    /// The domain `service` asks for; creates and checks the runtime directory when there is
    /// one. The clients' `iceoryx2.toml` is written by [`Runtime::create_node`].
    pub fn prepare(service: &ServiceConfig) -> Result<Runtime, RuntimeError> {
        let Some(dir) = runtime_dir_of(service) else {
            return Ok(Runtime { dir: None, config: Config::global_config().clone() });
        };
        if !dir.is_absolute() {
            return Err(RuntimeError::Unsafe { path: dir, reason: "must be an absolute path".into() });
        }
        ensure_private_dir(&dir)?;
        let root = dir.join(ICEORYX2_ROOT_DIR);
        ensure_private_dir(&root)?;
        let prefix = match previous_prefix(&dir.join(CLIENT_CONFIG_FILE)) {
            Some(p) => match foreign_segment(&p) {
                Some(why) => {
                    tracing::warn!(prefix = p, why, "iceoryx2 prefix not reused: a fresh one is chosen");
                    abandon(&root, &p);
                    new_prefix()
                }
                None => p,
            },
            None => new_prefix(),
        };
        let mut runtime = Runtime { dir: Some(dir), config: Config::default() };
        runtime.set_prefix(&prefix)?;
        Ok(runtime)
    }

    /// Switches to `prefix` (in the runtime directory's iceoryx2 root).
    fn set_prefix(&mut self, prefix: &str) -> Result<(), RuntimeError> {
        let dir = self.dir.clone().expect("only private domains change prefix");
        let mut root_text = dir.join(ICEORYX2_ROOT_DIR).to_string_lossy().into_owned();
        root_text.push('/');
        let root_path = IoxPath::new(root_text.as_bytes())
            .map_err(|e| RuntimeError::Iceoryx2(format!("root path {root_text:?}: {e:?}")))?;
        self.config.global.set_root_path(&root_path);
        self.config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|e| RuntimeError::Iceoryx2(format!("prefix {prefix:?}: {e:?}")))?;
        Ok(())
    }

    /// Writes the clients' `iceoryx2.toml` (atomically: clients read the old or the new one).
    fn write_client_file(&self) -> Result<(), RuntimeError> {
        let dir = self.dir.as_deref().expect("only private domains have a client file");
        let root_text = self.config.global.root_path().to_string();
        let prefix = self.prefix();
        let text = format!(
            "# Written by sentineld at start: the iceoryx2 domain of the daemon. Clients load this file\n\
             # (sentinel clients: SENTINEL_RUNTIME_DIR={}; others: iceoryx2's Config::from_file).\n\
             [global]\nroot-path = {}\nprefix = {}\n",
            dir.display(),
            toml::Value::String(root_text),
            toml::Value::String(prefix)
        );
        let file = dir.join(CLIENT_CONFIG_FILE);
        let tmp = dir.join(format!(".{CLIENT_CONFIG_FILE}.{}", std::process::id()));
        let _ = fs::remove_file(&tmp);
        let mut out =
            fs::OpenOptions::new().write(true).create_new(true).mode(0o640).open(&tmp).map_err(io_err(&tmp))?;
        out.write_all(text.as_bytes()).and_then(|()| out.sync_all()).map_err(io_err(&tmp))?;
        fs::rename(&tmp, &file).map_err(io_err(&file))?;
        Ok(())
    }

    /// The iceoryx2 configuration of every node, listing and clean-up of the daemon.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The runtime directory (`None`: iceoryx2's own domain).
    pub fn dir(&self) -> Option<&Path> {
        self.dir.as_deref()
    }

    /// The iceoryx2 prefix of the domain.
    pub fn prefix(&self) -> String {
        self.config.global.prefix.to_string()
    }

    /// Creates the daemon's node in the domain. In a private domain the global management
    /// segment is then made owner-only; if the node cannot be created (a segment made
    /// unusable), the domain moves to a fresh prefix once.
    pub fn create_node(&mut self, name: &str) -> Result<Node<ipc::Service>, RuntimeError> {
        let node_name = NodeName::new(name).map_err(|e| RuntimeError::Iceoryx2(format!("node name: {e:?}")))?;
        let private = self.dir.is_some();
        let build = |config: &Config| {
            if private {
                // Owner-only from its first instant (see the module's doc).
                precreate_global_segment(config).map_err(|e| format!("{e}"))?;
            }
            NodeBuilder::new()
                .name(&node_name)
                .config(config)
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(|e| format!("{e:?}"))
        };
        let node = match build(&self.config) {
            Ok(node) => node,
            Err(e) if self.dir.is_some() => {
                let old = self.prefix();
                let fresh = new_prefix();
                tracing::warn!(
                    error = ?e,
                    prefix = old,
                    fresh,
                    "cannot create the daemon's node in this iceoryx2 domain; moving to a fresh prefix"
                );
                if let Some(dir) = &self.dir {
                    abandon(&dir.join(ICEORYX2_ROOT_DIR), &old);
                }
                self.set_prefix(&fresh)?;
                build(&self.config).map_err(|e| RuntimeError::Iceoryx2(format!("creating the node: {e}")))?
            }
            Err(e) => {
                // iceoryx2's own domain: name a root path another user took.
                let root = self.config.global.root_path().to_string();
                let hint = match fs::symlink_metadata(&root) {
                    Ok(meta) if meta.uid() != euid() => format!(
                        "; {root} belongs to uid {}: remove it, or give the daemon a private domain \
                         (service.runtime_dir, docs/sentineld.md)",
                        meta.uid()
                    ),
                    _ => String::new(),
                };
                return Err(RuntimeError::Iceoryx2(format!("creating the node: {e}{hint}")));
            }
        };
        if self.dir.is_some() {
            self.seal_global_segment()?;
            // Only now: a client reading the file finds a domain in which nodes can be created.
            self.write_client_file()?;
        }
        Ok(node)
    }

    /// Checks that the global management segment iceoryx2 uses is the one the daemon made
    /// owner-only before the node; any other (an iceoryx2 with another layout made its own,
    /// 0666) is restricted to 0600 now, with a warning.
    fn seal_global_segment(&self) -> Result<(), RuntimeError> {
        let prefix = self.prefix();
        let ours = global_segment_name(&self.config);
        let mut sealed = 0;
        for (path, meta) in shm_files(&prefix).into_iter().filter(|(p, _)| is_global_segment(p)) {
            if path.file_name().is_some_and(|n| n == ours.as_str()) && meta.mode() & 0o077 == 0 {
                sealed += 1;
                continue;
            }
            tracing::warn!(
                path = %path.display(),
                mode = format!("{:o}", meta.mode() & 0o7777),
                "iceoryx2 made its own global management segment (not the owner-only one made before the node): \
                 restricting it to 0600 now"
            );
            if meta.uid() != euid() {
                return Err(RuntimeError::Unsafe {
                    path,
                    reason: format!("is owned by uid {}, not by this daemon's user", meta.uid()),
                });
            }
            fs::set_permissions(&path, fs::Permissions::from_mode(0o600)).map_err(io_err(&path))?;
            sealed += 1;
        }
        if sealed == 0 {
            tracing::warn!(prefix, "no iceoryx2 global management segment found in /dev/shm to restrict");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_prefixes_are_recognised() {
        let p = new_prefix();
        assert!(is_own_prefix(&p), "{p}");
        assert_ne!(p, new_prefix());
        for bad in ["iox2_", "sntl__", "sntl_0123456789ab", "sntl_0123456789AB_", "sntl_0123456789abc_"] {
            assert!(!is_own_prefix(bad), "{bad}");
        }
        assert!(FileName::new(p.as_bytes()).is_ok());
    }

    #[test]
    fn private_domain_is_created_owner_only_and_keeps_its_prefix() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("rt");
        let mut service = crate::config::DaemonConfig::default().service;
        service.runtime_dir = dir.clone();
        let mut first = Runtime::prepare(&service).unwrap();
        let node = first.create_node("runtime-test").unwrap();
        assert_eq!(fs::metadata(&dir).unwrap().mode() & 0o777, 0o750);
        assert_eq!(fs::metadata(dir.join(ICEORYX2_ROOT_DIR)).unwrap().mode() & 0o777, 0o750);
        let file = dir.join(CLIENT_CONFIG_FILE);
        assert_eq!(fs::metadata(&file).unwrap().mode() & 0o777, 0o640);
        let loaded =
            Config::from_file(&iceoryx2::prelude::FilePath::new(file.to_string_lossy().as_bytes()).unwrap()).unwrap();
        assert_eq!(&loaded, first.config(), "clients load exactly the daemon's configuration");
        drop(node);
        let second = Runtime::prepare(&service).unwrap();
        assert_eq!(second.prefix(), first.prefix(), "the prefix survives a restart");
        for (path, _) in shm_files(&first.prefix()) {
            let _ = fs::remove_file(path);
        }

        fs::set_permissions(&dir, fs::Permissions::from_mode(0o770)).unwrap();
        let e = Runtime::prepare(&service).unwrap_err().to_string();
        assert!(e.contains("writable by group"), "{e}");
        service.runtime_dir = PathBuf::from("relative/dir");
        let e = Runtime::prepare(&service).unwrap_err().to_string();
        assert!(e.contains("absolute"), "{e}");
    }

    #[test]
    fn the_global_segment_of_a_private_domain_is_owner_only() {
        let tmp = tempfile::tempdir().unwrap();
        let mut service = crate::config::DaemonConfig::default().service;
        service.runtime_dir = tmp.path().join("rt");
        let mut runtime = Runtime::prepare(&service).unwrap();
        let node = runtime.create_node("runtime-test").unwrap();
        let prefix = runtime.prefix();
        let segments: Vec<_> = shm_files(&prefix).into_iter().filter(|(p, _)| is_global_segment(p)).collect();
        assert_eq!(segments.len(), 1, "{segments:?}");
        assert_eq!(segments[0].1.mode() & 0o777, 0o600);
        // iceoryx2 opened the segment the daemon made owner-only before the node (never 0666).
        assert_eq!(segments[0].0.file_name().unwrap().to_str().unwrap(), global_segment_name(runtime.config()));
        assert!(!runtime.config().global.prefix.to_string().is_empty());
        // A second node of the domain (a client's) works with that segment.
        let client = NodeBuilder::new().config(runtime.config()).create::<ipc::Service>().unwrap();
        assert_ne!(client.id(), node.id());
        drop(client);
        assert!(node.config().global.root_path().to_string().starts_with(&tmp.path().display().to_string()));
        drop(node);
        for (path, _) in shm_files(&prefix) {
            let _ = fs::remove_file(path);
        }
    }

    /// The inotify events of `fd` (non-blocking) as (mask, name).
    fn inotify_events(fd: i32) -> Vec<(u32, String)> {
        let mut events = Vec::new();
        let mut buf = vec![0u8; 1 << 16];
        loop {
            // SAFETY: reading into a buffer we own, of its length.
            let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            if n <= 0 {
                return events;
            }
            let mut at = 0;
            while at + 16 <= n as usize {
                let word = |o: usize| u32::from_ne_bytes(buf[at + o..at + o + 4].try_into().unwrap());
                let (mask, len) = (word(4), word(12) as usize);
                let name = &buf[at + 16..at + 16 + len];
                let end = name.iter().position(|&b| b == 0).unwrap_or(len);
                events.push((mask, String::from_utf8_lossy(&name[..end]).into_owned()));
                at += 16 + len;
            }
        }
    }

    #[test]
    fn eight_fresh_domains_never_open_their_segment_to_others() {
        // SAFETY: plain inotify calls on a descriptor this test owns.
        let fd = unsafe { libc::inotify_init1(libc::IN_NONBLOCK | libc::IN_CLOEXEC) };
        assert!(fd >= 0, "inotify_init1: {}", io::Error::last_os_error());
        let shm = std::ffi::CString::new(SHM_DIR).unwrap();
        // SAFETY: as above; the path is a valid C string.
        let wd = unsafe { libc::inotify_add_watch(fd, shm.as_ptr(), libc::IN_CREATE | libc::IN_ATTRIB) };
        assert!(wd >= 0, "inotify_add_watch: {}", io::Error::last_os_error());
        for _ in 0..8 {
            let tmp = tempfile::tempdir().unwrap();
            let mut service = crate::config::DaemonConfig::default().service;
            service.runtime_dir = tmp.path().join("rt");
            let mut runtime = Runtime::prepare(&service).unwrap();
            let node = runtime.create_node("runtime-race").unwrap();
            let segment = global_segment_name(runtime.config());
            let mode = fs::metadata(Path::new(SHM_DIR).join(&segment)).unwrap().mode() & 0o777;
            let mine: Vec<u32> =
                inotify_events(fd).into_iter().filter(|(_, name)| *name == segment).map(|(m, _)| m).collect();
            assert!(mine.iter().any(|m| m & libc::IN_CREATE != 0), "{segment} created: {mine:?}");
            // A chmod (iceoryx2's 0666, then the daemon's 0600) would be an IN_ATTRIB event.
            assert!(mine.iter().all(|m| m & libc::IN_ATTRIB == 0), "{segment} changed mode: {mine:x?}");
            assert_eq!(mode, 0o600);
            let prefix = runtime.prefix();
            drop(node);
            for (path, _) in shm_files(&prefix) {
                let _ = fs::remove_file(path);
            }
        }
        // SAFETY: closing the descriptor this test opened.
        unsafe { libc::close(fd) };
    }
}
