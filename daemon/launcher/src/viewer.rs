//! The Python that runs the Rerun viewer (`python -m sentinel.view`), found the one way
//! `sentinel view` and the demo's `.rrd` files both use: `SENTINEL_PYTHON`, else a `python3` /
//! `python` in the folder of the running executable (the wheel installs `sentinel` into a
//! virtualenv's `bin/`, next to its Python), else `python3` on `PATH`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// What to install when `sentinel.view` or rerun-sdk is missing.
pub const VIEWER_INSTALL_HINT: &str = "pip install 'sentinel-robot-monitor[view]'";

/// The viewer's interpreter and where it was found (for messages).
#[derive(Debug, Clone)]
pub struct ViewerPython {
    /// The interpreter.
    pub path: PathBuf,
    /// `SENTINEL_PYTHON`, `beside the sentinel executable` or `on PATH`.
    pub found: &'static str,
}

/// Why the interpreter cannot run the viewer.
#[derive(Debug, thiserror::Error)]
pub enum ViewerMissing {
    /// It could not be started at all.
    #[error("cannot run the Python interpreter {path} ({found}): {cause}; set SENTINEL_PYTHON")]
    NoPython { path: String, found: &'static str, cause: std::io::Error },
    /// `sentinel.view` imports but rerun-sdk does not.
    #[error("the viewer needs the Rerun SDK, which {path} ({found}) cannot import: {VIEWER_INSTALL_HINT}")]
    NoRerun { path: String, found: &'static str },
    /// The `sentinel` Python package (and so `sentinel.view`) is not there.
    #[error(
        "{path} ({found}) has no `sentinel.view` (the `sentinel` Python package is not installed there): \
         {VIEWER_INSTALL_HINT}, or set SENTINEL_PYTHON to the Python that has it"
    )]
    NoView { path: String, found: &'static str },
    /// The probe itself failed (killed, or another exit status).
    #[error("probing {path} ({found}) failed: {status}")]
    ProbeFailed { path: String, found: &'static str, status: std::process::ExitStatus },
}

/// Exit status of the probe when `sentinel.view` is importable but rerun-sdk is not.
const NO_RERUN: i32 = 3;
/// Exit status of the probe when `sentinel.view` itself is not importable.
const NO_VIEW: i32 = 4;

impl ViewerPython {
    /// The interpreter to run the viewer with (see the module's doc).
    pub fn find() -> Self {
        if let Some(p) = std::env::var_os("SENTINEL_PYTHON").filter(|p| !p.is_empty()) {
            return Self { path: PathBuf::from(p), found: "SENTINEL_PYTHON" };
        }
        if let Some(dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf)) {
            for name in ["python3", "python"] {
                let candidate = dir.join(name);
                if candidate.is_file() {
                    return Self { path: candidate, found: "beside the sentinel executable" };
                }
            }
        }
        Self { path: PathBuf::from("python3"), found: "on PATH" }
    }

    /// Checks that it has `sentinel.view` and rerun-sdk, by `find_spec` (no rerun import).
    pub fn probe(&self) -> Result<(), ViewerMissing> {
        let probe = format!(
            "import importlib.util as u, sys\n\
             try:\n    view = u.find_spec('sentinel.view')\nexcept ImportError:\n    view = None\n\
             sys.exit({NO_VIEW} if view is None else {NO_RERUN} if u.find_spec('rerun') is None else 0)"
        );
        let (path, found) = (self.path.display().to_string(), self.found);
        let status = Command::new(&self.path)
            .args(["-c", &probe])
            .stdout(Stdio::null())
            .status()
            .map_err(|cause| ViewerMissing::NoPython { path: path.clone(), found, cause })?;
        match status.code() {
            Some(0) => Ok(()),
            Some(NO_RERUN) => Err(ViewerMissing::NoRerun { path, found }),
            Some(NO_VIEW) => Err(ViewerMissing::NoView { path, found }),
            _ => Err(ViewerMissing::ProbeFailed { path, found, status }),
        }
    }
}
