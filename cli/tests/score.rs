//! `sentinel score` picks its STAC settings: `--task`/`--config` when given, else the preset
//! named by the episode's `task`, else the built-in defaults, and says which it used.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use sentinel_core::episode::{Episode, EpisodeMeta};

const B: usize = 8;
const Q: usize = 4;

/// An episode of Q queries of B varied samples with the given shape, saved under `root/name`.
fn write_episode(root: &Path, name: &str, task: &str, (h, k, a): (usize, usize, usize)) -> PathBuf {
    let mut meta = EpisodeMeta::new(task, h, k, a, 5.0);
    meta.success = Some(false);
    let n = Q * B * h * a;
    let actions = (0..n).map(|i| ((i * 7919 % 1009) as f32 / 1009.0) + (i / (B * h * a)) as f32 * 0.1).collect();
    let episode = Episode { meta, batch: B, queries: Q, actions, executed: None, scalars: None, frames: None };
    let dir = root.join(name);
    episode.save_atomic(&dir).unwrap();
    dir
}

fn score(args: &[&str], episode: &Path) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_sentinel")).arg("score").arg(episode).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn settings_line(out: &Output) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout);
    stdout.lines().find(|l| l.starts_with("settings: ")).expect("a settings line").to_string()
}

#[test]
fn score_uses_the_episodes_task_preset() {
    let tmp = tempfile::tempdir().unwrap();
    let ep = write_episode(tmp.path(), "close", "close_box", (16, 4, 14));

    // No --task: close_box's preset (MMD 1/D, KDE bandwidth 1, grippers 0 and 7 dropped); its
    // batch of 32 is more than the 8 stored, so all of them are compared, with a note.
    let out = score(&[], &ep);
    assert_eq!(
        settings_line(&out),
        "settings: task close_box (the preset named by episode.json), mmd_gamma = inverse_dim, \
         kde_bandwidth = 1, mask = [1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13], all stored samples"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("comparing all of them"));

    // Flags still override the preset's values.
    let out = score(&["--mmd-gamma", "median", "--samples", "4"], &ep);
    assert_eq!(
        settings_line(&out),
        "settings: task close_box (the preset named by episode.json), mmd_gamma = median, \
         kde_bandwidth = 1, mask = [1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13], 4 samples per query (seed 0)"
    );

    // The JSON says the same.
    let out = score(&["--json"], &ep);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let settings = &json["settings"];
    assert_eq!(settings["task"], "close_box");
    assert_eq!(settings["task_from_episode"], true);
    assert_eq!(settings["mmd_gamma"], "inverse_dim");
    assert_eq!(settings["mask"].as_array().unwrap().len(), 12);
}

#[test]
fn score_without_a_matching_preset_uses_the_defaults_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    let toy = write_episode(tmp.path(), "toy", "toy", (4, 2, 2));
    assert_eq!(
        settings_line(&score(&[], &toy)),
        "settings: no task preset, built-in defaults: mmd_gamma = median, kde_bandwidth = max_eig, \
         mask = all dims, all stored samples"
    );

    // Named pusht, but not pusht's shape (h = 16, k = 8, |A| = 2): defaults, with a note.
    let odd = write_episode(tmp.path(), "odd", "pusht", (4, 2, 2));
    let out = score(&[], &odd);
    assert!(settings_line(&out).starts_with("settings: no task preset, built-in defaults: "));
    assert!(String::from_utf8_lossy(&out.stderr).contains("are not the preset's (16, 8, 2)"));
}

/// `sentinel score PATH`'s stderr, expecting a failure.
fn score_error(path: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_sentinel")).arg("score").arg(path).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    err
}

#[test]
fn score_on_something_that_is_not_an_episode_names_what_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    // A folder of episodes (a recording folder): the missing file and a way out.
    let recordings = tmp.path().join("rec");
    write_episode(&recordings, "ep-1", "pusht", (16, 8, 2));
    write_episode(&recordings, "ep-2", "pusht", (16, 8, 2));
    let err = score_error(&recordings);
    assert!(err.contains(&format!("{}: missing file", recordings.join("episode.json").display())), "{err}");
    assert!(err.contains("holds 2 episode folders, e.g. ep-1"), "{err}");
    // An empty folder: the missing file.
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = score_error(&empty);
    assert!(err.contains(&format!("{}: missing file", empty.join("episode.json").display())), "{err}");
    assert!(err.contains("is not an episode folder"), "{err}");
    // No such path, and a file: said as such, with what an episode is.
    let absent = tmp.path().join("absent");
    let err = score_error(&absent);
    assert!(err.contains(&format!("{}: no such folder", absent.display())), "{err}");
    assert!(err.contains("episode.json and actions.npy") && !err.contains("missing file"), "{err}");
    let file = tmp.path().join("file.txt");
    std::fs::write(&file, "x").unwrap();
    let err = score_error(&file);
    assert!(err.contains(&format!("{}: a file, not a folder", file.display())), "{err}");
}
