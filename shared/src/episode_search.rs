//! Finding recorded episodes under the paths a tool is given: each path is an episode directory,
//! or a folder searched recursively for them (the daemon's `<recording dir>/<task>/<episode>`
//! layout, a `sentinel demo --out` folder). Directories still being written by
//! [`Episode::save_atomic`](crate::episode::Episode::save_atomic) are skipped.

use std::path::{Path, PathBuf};

use crate::episode::{ACTIONS_FILE, META_FILE};

/// A path given that yields no episode, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NoEpisodeThere {
    /// The path given, or the folder that could not be listed.
    pub path: PathBuf,
    /// Why (`does not exist`, `cannot list directory: ...`).
    pub problem: String,
}

/// The episode directories under `inputs`, sorted within each folder, each once (by canonical
/// path), and the inputs that gave none.
pub fn find_episodes(inputs: &[PathBuf]) -> (Vec<PathBuf>, Vec<NoEpisodeThere>) {
    let mut found = Vec::new();
    let mut failures = Vec::new();
    let mut fail = |path: &Path, problem: String| failures.push(NoEpisodeThere { path: path.to_path_buf(), problem });
    for input in inputs {
        if !input.exists() {
            fail(input, "does not exist".into());
        } else if !input.is_dir() {
            fail(input, "is not a directory (an episode is a directory)".into());
        } else if is_episode_dir(input) {
            found.push(input.clone());
        } else {
            let before = found.len();
            walk(input, &mut found, &mut fail);
            if found.len() == before {
                fail(input, format!("no episodes found (no directory with {META_FILE} in it or below)"));
            }
        }
    }
    let mut seen = std::collections::HashSet::new();
    found.retain(|p| seen.insert(p.canonicalize().unwrap_or_else(|_| p.clone())));
    (found, failures)
}

/// Whether a directory holds an episode (or what is left of one, which loading then reports).
pub fn is_episode_dir(dir: &Path) -> bool {
    dir.join(META_FILE).exists() || dir.join(ACTIONS_FILE).exists()
}

/// Directories being written by `Episode::save_atomic`.
fn is_partial(dir: &Path) -> bool {
    dir.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.contains(".partial-"))
}

fn walk(dir: &Path, found: &mut Vec<PathBuf>, fail: &mut impl FnMut(&Path, String)) {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) => return fail(dir, format!("cannot list directory: {e}")),
    };
    let mut dirs: Vec<PathBuf> =
        entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir() && !is_partial(p)).collect();
    dirs.sort();
    for d in dirs {
        if is_episode_dir(&d) {
            found.push(d);
        } else {
            walk(&d, found, fail);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(dir: &Path) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(META_FILE), "{}").unwrap();
    }

    #[test]
    fn finds_episodes_sorted_once_and_skips_partial_ones() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path();
        episode(&root.join("task/ep-b"));
        episode(&root.join("task/ep-a"));
        episode(&root.join("task/ep-c.partial-123"));
        episode(&root.join("other/deeper/ep-z"));
        let inputs = vec![root.to_path_buf(), root.join("task/ep-a")];
        let (found, failures) = find_episodes(&inputs);
        assert!(failures.is_empty(), "{failures:?}");
        let names: Vec<_> = found.iter().map(|p| p.strip_prefix(root).unwrap().to_path_buf()).collect();
        let want: Vec<PathBuf> = ["other/deeper/ep-z", "task/ep-a", "task/ep-b"].iter().map(PathBuf::from).collect();
        assert_eq!(names, want);
    }

    #[test]
    fn inputs_without_episodes_say_why() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("f.txt");
        std::fs::write(&file, "x").unwrap();
        std::fs::create_dir(tmp.path().join("empty")).unwrap();
        let inputs = vec![tmp.path().join("missing"), file, tmp.path().join("empty")];
        let (found, failures) = find_episodes(&inputs);
        assert!(found.is_empty());
        let problems: Vec<_> = failures.iter().map(|f| f.problem.as_str()).collect();
        assert_eq!(problems[0], "does not exist");
        assert!(problems[1].starts_with("is not a directory"), "{}", problems[1]);
        assert!(problems[2].starts_with("no episodes found"), "{}", problems[2]);
    }
}
