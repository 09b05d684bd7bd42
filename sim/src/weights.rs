//! Where the policy weights are when no `--weights FILE` is given: found at run time, never
//! a path of the build machine baked into the binary.

use std::path::PathBuf;

/// The environment variable naming the policy weights file, checked first.
pub const WEIGHTS_ENV: &str = "SENTINEL_SIM_WEIGHTS";

/// The committed weights, relative to a repository root.
pub const WEIGHTS_IN_REPO: &str = "sim/weights/pusher-policy.safetensors";

/// No default weights could be found.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// `$SENTINEL_SIM_WEIGHTS` names no file.
    #[error("${WEIGHTS_ENV} = {0}: no such file")]
    EnvMissing(String),
    /// Nothing at any of the places looked at.
    #[error(
        "no policy weights {what}: ${WEIGHTS_ENV} is unset and {looked} {verb}; pass --weights FILE or set \
         ${WEIGHTS_ENV} (`sentinel-sim train` writes them)",
        what = if *.existing { "found" } else { "folder found to write into" },
        looked = .looked.join(" and "),
        verb = if *.existing { "do not exist" } else { "have no existing folder" }
    )]
    NotFound {
        /// Whether an existing file was wanted (to read) or a folder (to write).
        existing: bool,
        /// The paths looked at.
        looked: Vec<String>,
    },
}

/// The default `--weights`, resolved at run time: `$SENTINEL_SIM_WEIGHTS` when set, else
/// [`WEIGHTS_IN_REPO`] under the current folder, else under this executable's `../../` (a
/// cargo `target/<profile>/` inside the repository). With `existing`, the file must be there
/// (to read it); without, its folder (to write it). The error names every place looked at.
pub fn default_weights(existing: bool) -> Result<PathBuf, WeightsError> {
    if let Some(path) = std::env::var_os(WEIGHTS_ENV) {
        let path = PathBuf::from(path);
        if existing && !path.is_file() {
            return Err(WeightsError::EnvMissing(path.display().to_string()));
        }
        return Ok(path);
    }
    let mut candidates = Vec::new();
    if let Ok(dir) = std::env::current_dir() {
        candidates.push(dir.join(WEIGHTS_IN_REPO));
    }
    if let Some(root) = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.canonicalize().ok())
        .and_then(|exe| exe.parent()?.parent()?.parent().map(PathBuf::from))
    {
        candidates.push(root.join(WEIGHTS_IN_REPO));
    }
    let found = candidates.iter().find(|p| if existing { p.is_file() } else { p.parent().is_some_and(|d| d.is_dir()) });
    match found {
        Some(path) => Ok(path.clone()),
        None => Err(WeightsError::NotFound {
            existing,
            looked: candidates.iter().map(|p| p.display().to_string()).collect(),
        }),
    }
}
