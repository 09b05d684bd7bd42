//! The recorded-episode format `sentinel.episode.v1`: a directory readable with numpy alone.
//!
//! ```text
//! <episode>/episode.json      metadata (format, task, h, k, action_dim, rate_hz, success, ...)
//! <episode>/actions.npy       float32 [Q, B, h, A]: the B sampled chunks of each of the Q queries
//! <episode>/executed.npy      optional float32 [Q, h, A]: the chunk executed after each query
//! <episode>/scalars.npy       optional float32 [Q, S]: per-query scalars named in "scalars"
//! <episode>/frames.npy        optional uint8 [F, H, W, 3], with
//! <episode>/frame_steps.npy   int64 [F]: the env step of each frame
//! ```
//!
//! Query `q` happens at env step `q * k`. `docs/episode-format.md` describes the format for
//! people writing episodes from Python. Every error names the file and the field at fault.

use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// The `format` string of every episode this module reads and writes.
pub const EPISODE_FORMAT: &str = "sentinel.episode.v1";
/// Metadata file name.
pub const META_FILE: &str = "episode.json";
/// Sampled action chunks, float32 `[Q, B, h, A]`.
pub const ACTIONS_FILE: &str = "actions.npy";
/// Executed chunks, float32 `[Q, h, A]`.
pub const EXECUTED_FILE: &str = "executed.npy";
/// Per-query scalars, float32 `[Q, S]`.
pub const SCALARS_FILE: &str = "scalars.npy";
/// Camera frames, uint8 `[F, H, W, 3]`.
pub const FRAMES_FILE: &str = "frames.npy";
/// Env step of each frame, int64 `[F]`.
pub const FRAME_STEPS_FILE: &str = "frame_steps.npy";

/// The contents of `episode.json`. Keys this struct does not know are kept in `extra`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Value")]
pub struct EpisodeMeta {
    /// Always [`EPISODE_FORMAT`].
    pub format: String,
    /// Task name (e.g. `pusht`).
    pub task: String,
    /// Prediction horizon `h` (steps per chunk).
    pub h: usize,
    /// Execution horizon `k` (steps executed per query), `1 <= k < h`.
    pub k: usize,
    /// Dims per action `|A|`, before any mask.
    pub action_dim: usize,
    /// Control rate in Hz: env step `s` happens at `s / rate_hz` seconds.
    pub rate_hz: f64,
    /// Ground truth: `true` success, `false` failure, `None` unknown.
    pub success: Option<bool>,
    /// Task description (for the VLM monitor).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Time budget of the task in seconds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_limit_s: Option<f64>,
    /// Names of the columns of `scalars.npy`.
    pub scalars: Vec<String>,
    /// Whether the recording stopped early (client vanished, daemon shut down).
    pub aborted: bool,
    /// Any other keys, kept as they are.
    #[serde(flatten)]
    pub extra: Map<String, Value>,
}

/// Camera frames recorded with an episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Frames {
    /// Frame height in pixels.
    pub height: usize,
    /// Frame width in pixels.
    pub width: usize,
    /// RGB pixels, `[F, H, W, 3]` uint8.
    pub pixels: Vec<u8>,
    /// Env step of each of the F frames.
    pub steps: Vec<i64>,
}

impl Frames {
    /// Number of frames `F`.
    pub fn len(&self) -> usize {
        self.steps.len()
    }
    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }
    /// The `H x W x 3` pixels of frame `f`.
    pub fn frame(&self, f: usize) -> &[u8] {
        let n = self.height * self.width * 3;
        &self.pixels[f * n..(f + 1) * n]
    }
}

/// One recorded rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode.json`.
    pub meta: EpisodeMeta,
    /// Samples per query `B`.
    pub batch: usize,
    /// Number of queries `Q`.
    pub queries: usize,
    /// `[Q, B, h, A]` float32, C order.
    pub actions: Vec<f32>,
    /// `[Q, h, A]`: the chunk executed after each query.
    pub executed: Option<Vec<f32>>,
    /// `[Q, S]`: per-query scalars, columns named by `meta.scalars`.
    pub scalars: Option<Vec<f32>>,
    /// Camera frames.
    pub frames: Option<Frames>,
}

/// Why an episode could not be read or written. Each variant names the file, and the field
/// (JSON key, dtype, shape axis or array element) at fault.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    /// A required file does not exist.
    #[error("{}: missing file ({why})", path.display())]
    MissingFile { path: PathBuf, why: String },
    /// The path given as an episode is not a folder (it does not exist, or is a file).
    #[error(
        "{}: {why}; an episode is a folder holding {META_FILE} and {ACTIONS_FILE} (docs/episode-format.md)",
        path.display()
    )]
    NotAFolder { path: PathBuf, why: String },
    /// The file exists but cannot be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    /// `episode.json` is not valid JSON, or not an object.
    #[error("{}: malformed JSON: {message}", path.display())]
    Json { path: PathBuf, message: String },
    /// `episode.json` has an unknown `format`.
    #[error("{}: field `format`: unknown format {found:?}, expected {expected:?}", path.display())]
    UnknownFormat { path: PathBuf, found: String, expected: &'static str },
    /// A key of `episode.json` is missing, has the wrong type or an invalid value
    /// (e.g. `k >= h`).
    #[error("{}: field `{field}`: {problem}", path.display())]
    Field { path: PathBuf, field: String, problem: String },
    /// A `.npy` file that is empty, truncated or not in the npy format.
    #[error("{}: not a readable .npy file: {message}", path.display())]
    Npy { path: PathBuf, message: String },
    /// A `.npy` file whose dtype is not the one the format prescribes.
    #[error("{}: field `dtype`: found {found}, expected {expected}", path.display())]
    Dtype { path: PathBuf, found: String, expected: &'static str },
    /// A `.npy` file whose shape disagrees with the format or with `episode.json`.
    #[error("{}: field `shape`: found {found:?}, expected {expected} ({why})", path.display())]
    Shape { path: PathBuf, found: Vec<u64>, expected: String, why: String },
    /// NaN or infinity in an array that must be finite.
    #[error("{}: value {value} at {location} is not finite", path.display())]
    NonFinite { path: PathBuf, location: String, value: f32 },
    /// The in-memory episode is inconsistent (lengths disagree with its shape).
    #[error("episode to save: field `{field}`: {problem}")]
    Invalid { field: String, problem: String },
    /// `save_atomic` refuses to replace an existing directory.
    #[error("{}: already exists; episodes are never overwritten", path.display())]
    Exists { path: PathBuf },
}

fn describe(v: &Value) -> String {
    let text = v.to_string();
    let kind = match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    };
    if text.len() > 40 { kind.to_string() } else { format!("{kind} ({text})") }
}

/// A problem with one key, before the file name is known.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("field `{field}`: {problem}")]
pub struct MetaFieldError {
    /// The key at fault.
    pub field: String,
    /// What is wrong with it.
    pub problem: String,
    /// Set when the problem is an unknown `format` string.
    pub unknown_format: Option<String>,
}

fn bad(field: &str, problem: impl Into<String>) -> MetaFieldError {
    MetaFieldError { field: field.into(), problem: problem.into(), unknown_format: None }
}

struct Fields(Map<String, Value>);

impl Fields {
    fn required(&mut self, key: &str) -> Result<Value, MetaFieldError> {
        self.0.remove(key).ok_or_else(|| bad(key, "missing (required)"))
    }
    fn string(&mut self, key: &str) -> Result<String, MetaFieldError> {
        match self.required(key)? {
            Value::String(s) => Ok(s),
            other => Err(bad(key, format!("expected a string, found {}", describe(&other)))),
        }
    }
    fn count(&mut self, key: &str) -> Result<usize, MetaFieldError> {
        let v = self.required(key)?;
        v.as_u64()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| bad(key, format!("expected a non-negative integer, found {}", describe(&v))))
    }
    fn optional_positive(&mut self, key: &str) -> Result<Option<f64>, MetaFieldError> {
        match self.0.remove(key) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => match v.as_f64() {
                Some(x) if x.is_finite() && x > 0.0 => Ok(Some(x)),
                _ => Err(bad(key, format!("expected a positive number, found {}", describe(&v)))),
            },
        }
    }
}

impl TryFrom<Value> for EpisodeMeta {
    type Error = MetaFieldError;

    fn try_from(v: Value) -> Result<Self, MetaFieldError> {
        let Value::Object(map) = v else {
            return Err(bad("(top level)", format!("expected a JSON object, found {}", describe(&v))));
        };
        let mut f = Fields(map);
        let format = f.string("format")?;
        if format != EPISODE_FORMAT {
            return Err(MetaFieldError {
                field: "format".into(),
                problem: format!("unknown format {format:?}, expected {EPISODE_FORMAT:?}"),
                unknown_format: Some(format),
            });
        }
        let task = f.string("task")?;
        let h = f.count("h")?;
        let k = f.count("k")?;
        let action_dim = f.count("action_dim")?;
        let rate_hz = f.optional_positive("rate_hz")?.ok_or_else(|| bad("rate_hz", "missing (required)"))?;
        let success = match f.0.remove("success") {
            None | Some(Value::Null) => None,
            Some(Value::Bool(b)) => Some(b),
            Some(other) => {
                return Err(bad("success", format!("expected true, false or null, found {}", describe(&other))));
            }
        };
        let description = match f.0.remove("description") {
            None | Some(Value::Null) => None,
            Some(Value::String(s)) => Some(s),
            Some(other) => return Err(bad("description", format!("expected a string, found {}", describe(&other)))),
        };
        let time_limit_s = f.optional_positive("time_limit_s")?;
        let scalars = match f.0.remove("scalars") {
            None | Some(Value::Null) => Vec::new(),
            Some(Value::Array(items)) => items
                .into_iter()
                .map(|item| match item {
                    Value::String(s) => Ok(s),
                    other => Err(bad("scalars", format!("expected an array of names, found {}", describe(&other)))),
                })
                .collect::<Result<_, _>>()?,
            Some(other) => {
                return Err(bad("scalars", format!("expected an array of names, found {}", describe(&other))));
            }
        };
        let aborted = match f.0.remove("aborted") {
            None | Some(Value::Null) => false,
            Some(Value::Bool(b)) => b,
            Some(other) => return Err(bad("aborted", format!("expected a boolean, found {}", describe(&other)))),
        };
        let meta = EpisodeMeta {
            format,
            task,
            h,
            k,
            action_dim,
            rate_hz,
            success,
            description,
            time_limit_s,
            scalars,
            aborted,
            extra: f.0,
        };
        meta.check()?;
        Ok(meta)
    }
}

impl EpisodeMeta {
    /// Metadata for a new episode of `task` with the given shape; optional keys empty.
    pub fn new(task: impl Into<String>, h: usize, k: usize, action_dim: usize, rate_hz: f64) -> Self {
        Self {
            format: EPISODE_FORMAT.to_string(),
            task: task.into(),
            h,
            k,
            action_dim,
            rate_hz,
            success: None,
            description: None,
            time_limit_s: None,
            scalars: Vec::new(),
            aborted: false,
            extra: Map::new(),
        }
    }

    /// Checks the values that the types alone do not: `1 <= k < h`, `action_dim >= 1`,
    /// a positive finite rate and time limit, distinct non-empty scalar names, at most
    /// [`crate::wire::MAX_SCALARS`] of them (each is scored in a verdict slot of its own).
    pub fn check(&self) -> Result<(), MetaFieldError> {
        if self.format != EPISODE_FORMAT {
            return Err(MetaFieldError {
                field: "format".into(),
                problem: format!("unknown format {:?}, expected {EPISODE_FORMAT:?}", self.format),
                unknown_format: Some(self.format.clone()),
            });
        }
        if self.h < 2 {
            return Err(bad("h", format!("h = {} must be at least 2", self.h)));
        }
        if self.k == 0 {
            return Err(bad("k", "k = 0: at least one step must be executed per query"));
        }
        if self.k >= self.h {
            return Err(bad(
                "k",
                format!("k = {} must be smaller than h = {} (no overlap to compare)", self.k, self.h),
            ));
        }
        if self.action_dim == 0 {
            return Err(bad("action_dim", "must be at least 1"));
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(bad("rate_hz", format!("{} is not a positive number", self.rate_hz)));
        }
        if let Some(t) = self.time_limit_s
            && !(t.is_finite() && t > 0.0)
        {
            return Err(bad("time_limit_s", format!("{t} is not a positive number")));
        }
        if self.scalars.len() > crate::wire::MAX_SCALARS {
            return Err(bad(
                "scalars",
                format!(
                    "{} names, at most {} (each scalar is scored in a verdict slot of its own)",
                    self.scalars.len(),
                    crate::wire::MAX_SCALARS
                ),
            ));
        }
        for (i, name) in self.scalars.iter().enumerate() {
            if name.is_empty() || name.chars().any(|c| !(c.is_ascii_alphanumeric() || c == '_' || c == '-')) {
                return Err(bad("scalars", format!("name {name:?} must be non-empty ASCII letters, digits, _ or -")));
            }
            if self.scalars[..i].contains(name) {
                return Err(bad("scalars", format!("name {name:?} appears twice")));
            }
        }
        Ok(())
    }

    /// Parses `episode.json` text; errors name `path` and the key.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, EpisodeError> {
        let value: Value = serde_json::from_str(text)
            .map_err(|e| EpisodeError::Json { path: path.to_path_buf(), message: e.to_string() })?;
        EpisodeMeta::try_from(value).map_err(|e| match e.unknown_format {
            Some(found) => EpisodeError::UnknownFormat { path: path.to_path_buf(), found, expected: EPISODE_FORMAT },
            None => EpisodeError::Field { path: path.to_path_buf(), field: e.field, problem: e.problem },
        })
    }

    /// Seconds from the start of the episode to env step `step`.
    pub fn step_seconds(&self, step: usize) -> f64 {
        step as f64 / self.rate_hz
    }

    /// Seconds from the start of the episode to query `q` (env step `q * k`).
    pub fn query_seconds(&self, q: usize) -> f64 {
        self.step_seconds(q * self.k)
    }
}

/// An npy array read into memory, C order.
struct NpyArray<T> {
    shape: Vec<u64>,
    data: Vec<T>,
}

/// The element types episodes store, with their numpy names.
trait Element: npyz::Deserialize + npyz::AutoSerialize + Copy {
    const TYPE_CHAR: npyz::TypeChar;
    const SIZE: u64;
    const NAME: &'static str;
}
impl Element for f32 {
    const TYPE_CHAR: npyz::TypeChar = npyz::TypeChar::Float;
    const SIZE: u64 = 4;
    const NAME: &'static str = "float32 ('<f4')";
}
impl Element for u8 {
    const TYPE_CHAR: npyz::TypeChar = npyz::TypeChar::Uint;
    const SIZE: u64 = 1;
    const NAME: &'static str = "uint8 ('|u1')";
}
impl Element for i64 {
    const TYPE_CHAR: npyz::TypeChar = npyz::TypeChar::Int;
    const SIZE: u64 = 8;
    const NAME: &'static str = "int64 ('<i8')";
}

fn read_npy<T: Element>(path: &Path) -> Result<NpyArray<T>, EpisodeError> {
    let bytes = fs::read(path).map_err(|source| match source.kind() {
        io::ErrorKind::NotFound => EpisodeError::MissingFile { path: path.to_path_buf(), why: "required".into() },
        _ => EpisodeError::Io { path: path.to_path_buf(), source },
    })?;
    if bytes.is_empty() {
        return Err(EpisodeError::Npy { path: path.to_path_buf(), message: "the file is empty".into() });
    }
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| EpisodeError::Npy { path: path.to_path_buf(), message: format!("bad header: {e}") })?;
    let dtype = npy.dtype();
    let matches = match &dtype {
        npyz::DType::Plain(ts) => ts.type_char() == T::TYPE_CHAR && ts.size_field() == T::SIZE,
        _ => false,
    };
    if !matches {
        let found = match &dtype {
            npyz::DType::Plain(ts) => format!("'{ts}'"),
            npyz::DType::Array(..) => "an array dtype".into(),
            npyz::DType::Record(..) => "a structured dtype".into(),
        };
        return Err(EpisodeError::Dtype { path: path.to_path_buf(), found, expected: T::NAME });
    }
    let shape = npy.shape().to_vec();
    let order = npy.order();
    let expected_len: u64 = shape.iter().product();
    let data: Vec<T> = npy.into_vec().map_err(|e| EpisodeError::Npy {
        path: path.to_path_buf(),
        message: format!("data does not match header shape {shape:?} ({e}); is the file truncated?"),
    })?;
    if data.len() as u64 != expected_len {
        return Err(EpisodeError::Npy {
            path: path.to_path_buf(),
            message: format!("holds {} values, header shape {shape:?} needs {expected_len}", data.len()),
        });
    }
    let data = if order == npyz::Order::Fortran && shape.len() > 1 { fortran_to_c(&data, &shape) } else { data };
    Ok(NpyArray { shape, data })
}

/// Reorders a Fortran-order (column-major) array into C order.
fn fortran_to_c<T: Copy>(data: &[T], shape: &[u64]) -> Vec<T> {
    let dims: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
    let mut out = Vec::with_capacity(data.len());
    let mut index = vec![0usize; dims.len()];
    for _ in 0..data.len() {
        // Fortran offset: the first axis varies fastest.
        let mut offset = 0;
        let mut stride = 1;
        for (i, &d) in index.iter().zip(&dims) {
            offset += i * stride;
            stride *= d;
        }
        out.push(data[offset]);
        // Advance the C-order index: the last axis varies fastest.
        for axis in (0..dims.len()).rev() {
            index[axis] += 1;
            if index[axis] < dims[axis] {
                break;
            }
            index[axis] = 0;
        }
    }
    out
}

#[cfg(test)]
fn write_npy<T: Element>(path: &Path, shape: &[u64], data: &[T]) -> Result<(), EpisodeError> {
    use npyz::WriterBuilder;
    let io_err = |source| EpisodeError::Io { path: path.to_path_buf(), source };
    let file = fs::File::create(path).map_err(io_err)?;
    let mut out = BufWriter::new(file);
    let mut writer =
        npyz::WriteOptions::new().default_dtype().shape(shape).writer(&mut out).begin_nd().map_err(io_err)?;
    writer.extend(data.iter().copied()).map_err(io_err)?;
    writer.finish().map_err(io_err)?;
    let file = out.into_inner().map_err(|e| io_err(e.into_error()))?;
    file.sync_all().map_err(io_err)
}

fn shape_err(path: &Path, found: &[u64], expected: String, why: impl Into<String>) -> EpisodeError {
    EpisodeError::Shape { path: path.to_path_buf(), found: found.to_vec(), expected, why: why.into() }
}

/// The first non-finite value of `data` viewed with `shape`, as an index list.
fn first_non_finite(data: &[f32], shape: &[usize]) -> Option<(Vec<usize>, f32)> {
    let i = data.iter().position(|v| !v.is_finite())?;
    let mut index = vec![0; shape.len()];
    let mut rest = i;
    for axis in (0..shape.len()).rev() {
        index[axis] = rest % shape[axis];
        rest /= shape[axis];
    }
    Some((index, data[i]))
}

/// Why a folder without `episode.json` is no episode, with a hint when it holds episode
/// folders (a recording folder given in place of one of its episodes).
fn missing_meta_hint(dir: &Path) -> String {
    let mut inner: Vec<String> = fs::read_dir(dir)
        .map(|entries| {
            entries
                .flatten()
                .filter(|e| e.path().join(META_FILE).is_file())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    inner.sort();
    match inner.first() {
        None => format!("every episode needs it: {} is not an episode folder", dir.display()),
        Some(first) => format!(
            "every episode needs it; {} holds {}, e.g. {first}: give one of them",
            dir.display(),
            if inner.len() == 1 { "1 episode folder".to_string() } else { format!("{} episode folders", inner.len()) }
        ),
    }
}

impl Episode {
    /// Reads the episode stored in `dir`. Errors name the file and the field at fault.
    pub fn load(dir: &Path) -> Result<Episode, EpisodeError> {
        if !dir.is_dir() {
            let why = if dir.exists() { "a file, not a folder" } else { "no such folder" };
            return Err(EpisodeError::NotAFolder { path: dir.to_path_buf(), why: why.into() });
        }
        let meta_path = dir.join(META_FILE);
        let text = fs::read_to_string(&meta_path).map_err(|source| match source.kind() {
            io::ErrorKind::NotFound => {
                EpisodeError::MissingFile { path: meta_path.clone(), why: missing_meta_hint(dir) }
            }
            _ => EpisodeError::Io { path: meta_path.clone(), source },
        })?;
        let meta = EpisodeMeta::from_json(&text, &meta_path)?;
        let (h, a) = (meta.h as u64, meta.action_dim as u64);

        let path = dir.join(ACTIONS_FILE);
        let actions = read_npy::<f32>(&path)?;
        let s = &actions.shape;
        let expected = format!("[Q, B, h = {h}, action_dim = {a}]");
        if s.len() != 4 {
            return Err(shape_err(&path, s, expected, format!("{} axes instead of 4", s.len())));
        }
        if s[2] != h {
            return Err(shape_err(&path, s, expected, format!("axis 2 is {} but episode.json has h = {h}", s[2])));
        }
        if s[3] != a {
            return Err(shape_err(
                &path,
                s,
                expected,
                format!("axis 3 is {} but episode.json has action_dim = {a}", s[3]),
            ));
        }
        // Q = 0 is an episode ended before its first check: recorded, scored as empty.
        if s[1] == 0 {
            return Err(shape_err(&path, s, expected, "no samples per query (B = 0)"));
        }
        let (queries, batch) = (s[0] as usize, s[1] as usize);
        let dims = [queries, batch, meta.h, meta.action_dim];
        if let Some((i, value)) = first_non_finite(&actions.data, &dims) {
            let location = format!("query {}, sample {}, step {}, dim {}", i[0], i[1], i[2], i[3]);
            return Err(EpisodeError::NonFinite { path, location, value });
        }

        let q = queries as u64;
        let path = dir.join(EXECUTED_FILE);
        let executed = if path.exists() {
            let ex = read_npy::<f32>(&path)?;
            let expected = format!("[Q = {q}, h = {h}, action_dim = {a}]");
            if ex.shape != [q, h, a] {
                let why = if ex.shape.len() != 3 {
                    format!("{} axes instead of 3", ex.shape.len())
                } else {
                    "must match actions.npy's Q and episode.json's h and action_dim".into()
                };
                return Err(shape_err(&path, &ex.shape, expected, why));
            }
            if let Some((i, value)) = first_non_finite(&ex.data, &[queries, meta.h, meta.action_dim]) {
                let location = format!("query {}, step {}, dim {}", i[0], i[1], i[2]);
                return Err(EpisodeError::NonFinite { path, location, value });
            }
            Some(ex.data)
        } else {
            None
        };

        let path = dir.join(SCALARS_FILE);
        let ns = meta.scalars.len() as u64;
        let scalars = if path.exists() {
            let sc = read_npy::<f32>(&path)?;
            let expected = format!("[Q = {q}, S = {ns}]");
            if sc.shape.len() != 2 {
                return Err(shape_err(&path, &sc.shape, expected, format!("{} axes instead of 2", sc.shape.len())));
            }
            if sc.shape[0] != q {
                return Err(shape_err(&path, &sc.shape, expected, "axis 0 must match actions.npy's Q"));
            }
            if sc.shape[1] != ns {
                let why = format!("episode.json field `scalars` names {ns} scalars, the file has {}", sc.shape[1]);
                return Err(shape_err(&path, &sc.shape, expected, why));
            }
            if let Some((i, value)) = first_non_finite(&sc.data, &[queries, meta.scalars.len()]) {
                let location = format!("query {}, scalar {:?}", i[0], meta.scalars[i[1]]);
                return Err(EpisodeError::NonFinite { path, location, value });
            }
            Some(sc.data)
        } else if ns > 0 {
            return Err(EpisodeError::MissingFile {
                path,
                why: format!("episode.json field `scalars` names {ns} scalars"),
            });
        } else {
            None
        };

        let frames = Self::load_frames(dir)?;
        Ok(Episode { meta, batch, queries, actions: actions.data, executed, scalars, frames })
    }

    fn load_frames(dir: &Path) -> Result<Option<Frames>, EpisodeError> {
        let (fpath, spath) = (dir.join(FRAMES_FILE), dir.join(FRAME_STEPS_FILE));
        match (fpath.exists(), spath.exists()) {
            (false, false) => return Ok(None),
            (true, false) => {
                return Err(EpisodeError::MissingFile { path: spath, why: "frames.npy needs it".into() });
            }
            (false, true) => {
                return Err(EpisodeError::MissingFile { path: fpath, why: "frame_steps.npy names frames".into() });
            }
            (true, true) => {}
        }
        let px = read_npy::<u8>(&fpath)?;
        let steps = read_npy::<i64>(&spath)?;
        if px.shape.len() != 4 || px.shape[3] != 3 {
            return Err(shape_err(&fpath, &px.shape, "[F, H, W, 3]".into(), "RGB frames"));
        }
        if steps.shape != [px.shape[0]] {
            return Err(shape_err(&spath, &steps.shape, format!("[F = {}]", px.shape[0]), "one step per frame"));
        }
        Ok(Some(Frames {
            height: px.shape[1] as usize,
            width: px.shape[2] as usize,
            pixels: px.data,
            steps: steps.data,
        }))
    }

    /// Floats in one chunk, `h * action_dim`.
    pub fn chunk_len(&self) -> usize {
        self.meta.h * self.meta.action_dim
    }

    /// The `B * h * A` floats of query `q`.
    pub fn query_batch(&self, q: usize) -> &[f32] {
        let n = self.batch * self.chunk_len();
        &self.actions[q * n..(q + 1) * n]
    }

    /// The `h * A` floats executed after query `q`, when recorded.
    pub fn executed_chunk(&self, q: usize) -> Option<&[f32]> {
        let n = self.chunk_len();
        self.executed.as_ref().map(|e| &e[q * n..(q + 1) * n])
    }

    /// Scalar column `s` at query `q`, when recorded.
    pub fn scalar(&self, q: usize, s: usize) -> Option<f32> {
        let ns = self.meta.scalars.len();
        self.scalars.as_ref().map(|v| v[q * ns + s])
    }

    /// Checks that every array's length agrees with the shape (`queries`, `batch`, `meta`)
    /// and that the metadata is valid.
    pub fn validate(&self) -> Result<(), EpisodeError> {
        let invalid = |field: &str, problem: String| EpisodeError::Invalid { field: field.into(), problem };
        self.meta.check().map_err(|e| invalid(&format!("meta.{}", e.field), e.problem))?;
        let chunk = self.chunk_len();
        if self.batch == 0 {
            return Err(invalid("batch", "B = 0: at least one sample per query".into()));
        }
        let want = self.queries * self.batch * chunk;
        if self.actions.len() != want {
            return Err(invalid("actions", format!("{} floats, Q x B x h x A = {want}", self.actions.len())));
        }
        if let Some(e) = &self.executed
            && e.len() != self.queries * chunk
        {
            return Err(invalid("executed", format!("{} floats, Q x h x A = {}", e.len(), self.queries * chunk)));
        }
        let ns = self.meta.scalars.len();
        match &self.scalars {
            Some(s) if s.len() != self.queries * ns => {
                return Err(invalid("scalars", format!("{} floats, Q x S = {}", s.len(), self.queries * ns)));
            }
            None if ns > 0 => return Err(invalid("scalars", format!("meta names {ns} scalars but none are stored"))),
            _ => {}
        }
        if let Some(f) = &self.frames
            && f.pixels.len() != f.len() * f.height * f.width * 3
        {
            return Err(invalid(
                "frames",
                format!("{} bytes, F x H x W x 3 = {}", f.pixels.len(), f.len() * f.height * f.width * 3),
            ));
        }
        Ok(())
    }

    /// Writes the episode to `dir`, which must not exist yet: everything goes into the sibling
    /// `<dir>.partial-<pid>` first, which is then renamed, so `dir` is either complete or absent.
    /// The same path as the daemon's streamed recordings ([`EpisodeWriter`]).
    pub fn save_atomic(&self, dir: &Path) -> Result<(), EpisodeError> {
        self.validate()?;
        let mut writer = EpisodeWriter::create(dir, self.meta.clone(), self.batch)?;
        let result = writer
            .append_queries(
                self.queries,
                &self.actions,
                self.executed.as_deref(),
                self.scalars.as_deref().unwrap_or(&[]),
            )
            .and_then(|()| match &self.frames {
                Some(f) if !f.is_empty() => writer.append_frames(f.height, f.width, &f.pixels, &f.steps),
                _ => Ok(()),
            });
        match result {
            Ok(()) => writer.finish().map(|_| ()),
            Err(e) => {
                writer.abandon();
                Err(e)
            }
        }
    }
}

/// Bytes of every `.npy` header [`EpisodeWriter`] writes (magic, version, length and the
/// dict padded with spaces): room for any shape, so the header is rewritten in place when the
/// number of rows is known. A multiple of 64, as numpy aligns its own headers.
pub const STREAM_HEADER_LEN: usize = 256;

/// The `.npy` header of an array of `descr` (e.g. `<f4`) and `shape`, C order, padded to
/// [`STREAM_HEADER_LEN`] bytes.
fn npy_header(descr: &str, shape: &[u64]) -> Vec<u8> {
    let dims = match shape {
        [one] => format!("{one},"),
        _ => shape.iter().map(u64::to_string).collect::<Vec<_>>().join(", "),
    };
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({dims}), }}");
    let mut out = Vec::with_capacity(STREAM_HEADER_LEN);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&((STREAM_HEADER_LEN - 10) as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(STREAM_HEADER_LEN - 1, b' ');
    out.push(b'\n');
    debug_assert_eq!(out.len(), STREAM_HEADER_LEN, "shape {shape:?} fits the header");
    out
}

/// Creates a recording directory (and its parents), `rwxr-x---` on Unix.
fn create_private_dir(path: &Path, recursive: bool) -> io::Result<()> {
    let mut builder = fs::DirBuilder::new();
    builder.recursive(recursive);
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o750);
    builder.create(path)
}

/// Creates a new recording file, `rw-r-----` on Unix.
fn create_private_file(path: &Path) -> io::Result<fs::File> {
    let mut options = fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o640);
    options.open(path)
}

/// One `.npy` file written row by row: a placeholder header, the data as it comes, then the
/// header rewritten with the final number of rows (axis 0).
struct NpyStream {
    path: PathBuf,
    out: BufWriter<fs::File>,
    descr: &'static str,
    /// The shape after axis 0.
    tail: Vec<u64>,
    rows: u64,
}

impl NpyStream {
    fn create(path: PathBuf, descr: &'static str, tail: Vec<u64>) -> Result<Self, EpisodeError> {
        let file = create_private_file(&path).map_err(|source| EpisodeError::Io { path: path.clone(), source })?;
        let mut stream = NpyStream { out: BufWriter::with_capacity(64 * 1024, file), path, descr, tail, rows: 0 };
        let header = stream.header();
        stream.write(&header)?;
        Ok(stream)
    }

    fn header(&self) -> Vec<u8> {
        let mut shape = Vec::with_capacity(1 + self.tail.len());
        shape.push(self.rows);
        shape.extend_from_slice(&self.tail);
        npy_header(self.descr, &shape)
    }

    fn write(&mut self, bytes: &[u8]) -> Result<(), EpisodeError> {
        self.out.write_all(bytes).map_err(|source| EpisodeError::Io { path: self.path.clone(), source })
    }

    /// Appends little-endian values (`N` bytes each) converted through a stack buffer.
    fn write_le<T: Copy, const N: usize>(&mut self, data: &[T], le: impl Fn(T) -> [u8; N]) -> Result<(), EpisodeError> {
        let mut buf = [0u8; 8192];
        for part in data.chunks(buf.len() / N) {
            for (dst, &v) in buf.chunks_exact_mut(N).zip(part) {
                dst.copy_from_slice(&le(v));
            }
            let len = part.len() * N;
            self.out.write_all(&buf[..len]).map_err(|source| EpisodeError::Io { path: self.path.clone(), source })?;
        }
        Ok(())
    }

    /// Flushes, rewrites the header with the final row count and syncs the file.
    fn finish(mut self) -> Result<(), EpisodeError> {
        use std::io::{Seek, SeekFrom};
        let header = self.header();
        let io_err = |source| EpisodeError::Io { path: self.path.clone(), source };
        self.out.flush().map_err(io_err)?;
        let file = self.out.get_mut();
        file.seek(SeekFrom::Start(0)).map_err(io_err)?;
        file.write_all(&header).map_err(io_err)?;
        file.sync_all().map_err(io_err)
    }
}

/// Streams an episode to disk as it happens, in the `sentinel.episode.v1` format: every array
/// is appended as queries and frames come, into `<dir>.partial-<pid>`; [`EpisodeWriter::finish`]
/// fixes the `.npy` headers, writes `episode.json` last, syncs and renames the directory to
/// `dir`. Memory use does not grow with the episode. Files are `rw-r-----`, directories
/// `rwxr-x---` (Unix). `executed.npy` is kept only when every query carried an executed chunk.
pub struct EpisodeWriter {
    dir: PathBuf,
    partial: PathBuf,
    meta: EpisodeMeta,
    batch: usize,
    queries: usize,
    actions: NpyStream,
    /// `None` once a query came without an executed chunk.
    executed: Option<NpyStream>,
    scalars: Option<NpyStream>,
    /// Frames (pixels, steps) and their size, from the first frame on.
    frames: Option<(NpyStream, NpyStream, usize, usize)>,
    bytes: u64,
}

impl EpisodeWriter {
    /// Starts an episode of `meta`'s shape with `batch` samples per query, to be saved as
    /// `dir` (which must not exist); creates `<dir>.partial-<pid>` and the array files.
    pub fn create(dir: &Path, meta: EpisodeMeta, batch: usize) -> Result<EpisodeWriter, EpisodeError> {
        meta.check().map_err(|e| EpisodeError::Invalid { field: format!("meta.{}", e.field), problem: e.problem })?;
        if batch == 0 {
            return Err(EpisodeError::Invalid { field: "batch".into(), problem: "B = 0".into() });
        }
        if dir.exists() {
            return Err(EpisodeError::Exists { path: dir.to_path_buf() });
        }
        let name = dir.file_name().ok_or_else(|| EpisodeError::Invalid {
            field: "dir".into(),
            problem: format!("{} has no final component", dir.display()),
        })?;
        let mut partial_name = name.to_os_string();
        partial_name.push(format!(".partial-{}", std::process::id()));
        let partial = dir.with_file_name(partial_name);
        if partial.exists() {
            // Left by an earlier failed save of this process: it never held a complete episode.
            fs::remove_dir_all(&partial).map_err(|source| EpisodeError::Io { path: partial.clone(), source })?;
        }
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            create_private_dir(parent, true)
                .map_err(|source| EpisodeError::Io { path: parent.to_path_buf(), source })?;
        }
        create_private_dir(&partial, false).map_err(|source| EpisodeError::Io { path: partial.clone(), source })?;
        let streams = (|| {
            let (b, h, a) = (batch as u64, meta.h as u64, meta.action_dim as u64);
            let actions = NpyStream::create(partial.join(ACTIONS_FILE), "<f4", vec![b, h, a])?;
            let executed = Some(NpyStream::create(partial.join(EXECUTED_FILE), "<f4", vec![h, a])?);
            let scalars = match meta.scalars.len() {
                0 => None,
                n => Some(NpyStream::create(partial.join(SCALARS_FILE), "<f4", vec![n as u64])?),
            };
            Ok((actions, executed, scalars))
        })();
        let (actions, executed, scalars) = match streams {
            Ok(s) => s,
            Err(e) => {
                let _ = fs::remove_dir_all(&partial);
                return Err(e);
            }
        };
        let bytes = (STREAM_HEADER_LEN * (2 + scalars.is_some() as usize)) as u64;
        Ok(EpisodeWriter {
            dir: dir.to_path_buf(),
            partial,
            meta,
            batch,
            queries: 0,
            actions,
            executed,
            scalars,
            frames: None,
            bytes,
        })
    }

    /// Appends `n` queries: `actions` holds `n x B x h x A` floats, `executed` `n x h x A`
    /// (`None` when any of the `n` lacked its executed chunk: `executed.npy` is then dropped),
    /// `scalars` `n x S`.
    pub fn append_queries(
        &mut self,
        n: usize,
        actions: &[f32],
        executed: Option<&[f32]>,
        scalars: &[f32],
    ) -> Result<(), EpisodeError> {
        let chunk = self.meta.h * self.meta.action_dim;
        let ns = self.meta.scalars.len();
        let invalid = |field: &str, problem: String| Err(EpisodeError::Invalid { field: field.into(), problem });
        if actions.len() != n * self.batch * chunk {
            return invalid(
                "actions",
                format!("{} floats for {n} queries of B x h x A = {}", actions.len(), self.batch * chunk),
            );
        }
        if let Some(e) = executed
            && e.len() != n * chunk
        {
            return invalid("executed", format!("{} floats for {n} queries of h x A = {chunk}", e.len()));
        }
        if scalars.len() != n * ns {
            return invalid("scalars", format!("{} floats for {n} queries of S = {ns}", scalars.len()));
        }
        self.actions.write_le(actions, f32::to_le_bytes)?;
        self.actions.rows += n as u64;
        match (executed, self.executed.as_mut()) {
            (Some(e), Some(stream)) => {
                stream.write_le(e, f32::to_le_bytes)?;
                stream.rows += n as u64;
            }
            (None, Some(_)) if n > 0 => self.executed = None, // its file is removed at finish
            _ => {}
        }
        if let Some(stream) = self.scalars.as_mut() {
            stream.write_le(scalars, f32::to_le_bytes)?;
            stream.rows += n as u64;
        }
        self.queries += n;
        self.bytes += 4 * (actions.len() + executed.map_or(0, <[f32]>::len) + scalars.len()) as u64;
        Ok(())
    }

    /// Appends RGB frames of `height x width` (`pixels` holds `steps.len()` of them); every
    /// frame of an episode has the size of its first.
    pub fn append_frames(
        &mut self,
        height: usize,
        width: usize,
        pixels: &[u8],
        steps: &[i64],
    ) -> Result<(), EpisodeError> {
        let invalid = |problem: String| Err(EpisodeError::Invalid { field: "frames".into(), problem });
        if pixels.len() != steps.len() * height * width * 3 {
            return invalid(format!("{} bytes for {} frames of {height} x {width} x 3", pixels.len(), steps.len()));
        }
        if steps.is_empty() {
            return Ok(());
        }
        if self.frames.is_none() {
            let px = NpyStream::create(self.partial.join(FRAMES_FILE), "|u1", vec![height as u64, width as u64, 3])?;
            let st = NpyStream::create(self.partial.join(FRAME_STEPS_FILE), "<i8", vec![])?;
            self.bytes += 2 * STREAM_HEADER_LEN as u64;
            self.frames = Some((px, st, height, width));
        }
        let (px, st, h, w) = self.frames.as_mut().expect("just created");
        if (*h, *w) != (height, width) {
            return invalid(format!("{height} x {width}, but the episode's frames are {h} x {w}"));
        }
        px.write(pixels)?;
        px.rows += steps.len() as u64;
        st.write_le(steps, i64::to_le_bytes)?;
        st.rows += steps.len() as u64;
        self.bytes += (pixels.len() + 8 * steps.len()) as u64;
        Ok(())
    }

    /// The metadata `episode.json` will hold (set the label before [`EpisodeWriter::finish`]).
    pub fn meta_mut(&mut self) -> &mut EpisodeMeta {
        &mut self.meta
    }

    /// The metadata `episode.json` will hold.
    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// Queries appended so far.
    pub fn queries(&self) -> usize {
        self.queries
    }

    /// Bytes written so far (headers included; `episode.json` is added by `finish`).
    pub fn bytes_written(&self) -> u64 {
        self.bytes
    }

    /// The directory being written.
    pub fn partial_dir(&self) -> &Path {
        &self.partial
    }

    /// The directory the episode is renamed to.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Completes the episode: final headers, `episode.json` (last), sync, rename to `dir`.
    /// Returns the bytes the episode holds. On error the partial directory is removed.
    pub fn finish(self) -> Result<u64, EpisodeError> {
        let partial = self.partial.clone();
        let result = self.finish_inner();
        if result.is_err() {
            let _ = fs::remove_dir_all(&partial);
        }
        result
    }

    fn finish_inner(self) -> Result<u64, EpisodeError> {
        let EpisodeWriter { dir, partial, meta, actions, executed, scalars, frames, mut bytes, queries, .. } = self;
        actions.finish()?;
        match executed {
            Some(stream) if queries > 0 => stream.finish()?,
            _ => {
                // A query lacked its executed chunk (or there was none): no executed.npy.
                let path = partial.join(EXECUTED_FILE);
                let removed = fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
                fs::remove_file(&path).map_err(|source| EpisodeError::Io { path: path.clone(), source })?;
                bytes = bytes.saturating_sub(removed);
            }
        }
        if let Some(stream) = scalars {
            stream.finish()?;
        }
        if let Some((px, st, _, _)) = frames {
            px.finish()?;
            st.finish()?;
        }
        // The metadata goes last: a directory with episode.json has all its arrays.
        let path = partial.join(META_FILE);
        let mut text = serde_json::to_string_pretty(&meta)
            .map_err(|e| EpisodeError::Json { path: path.clone(), message: e.to_string() })?;
        text.push('\n');
        let io_err = |source| EpisodeError::Io { path: path.clone(), source };
        let mut file = create_private_file(&path).map_err(io_err)?;
        file.write_all(text.as_bytes()).map_err(io_err)?;
        file.sync_all().map_err(io_err)?;
        bytes += text.len() as u64;
        if dir.exists() {
            return Err(EpisodeError::Exists { path: dir });
        }
        fs::rename(&partial, &dir).map_err(|source| EpisodeError::Io { path: dir.clone(), source })?;
        Ok(bytes)
    }

    /// Gives the episode up: removes the partial directory.
    pub fn abandon(self) {
        let _ = fs::remove_dir_all(&self.partial);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_episode() -> Episode {
        let mut meta = EpisodeMeta::new("pusht", 4, 2, 3, 10.0);
        meta.success = Some(false);
        meta.description = Some("push the T".into());
        meta.scalars = vec!["ddpm_loss".into()];
        meta.extra.insert("seed".into(), Value::from(7));
        let (q, b) = (3, 2);
        let actions: Vec<f32> = (0..q * b * 12).map(|i| i as f32 * 0.5 - 3.0).collect();
        Episode {
            meta,
            batch: b,
            queries: q,
            actions,
            executed: Some((0..q * 12).map(|i| i as f32).collect()),
            scalars: Some(vec![0.1, 0.2, 0.3]),
            frames: Some(Frames { height: 2, width: 1, pixels: (0..12).collect(), steps: vec![0, 2] }),
        }
    }

    #[test]
    fn round_trip_keeps_everything() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("ep");
        let ep = sample_episode();
        ep.save_atomic(&dir).unwrap();
        let back = Episode::load(&dir).unwrap();
        assert_eq!(back, ep);
        assert_eq!(back.query_batch(1), &ep.actions[24..48]);
        assert_eq!(back.executed_chunk(2).unwrap()[0], 24.0);
        assert_eq!(back.scalar(2, 0), Some(0.3));
        assert_eq!(back.frames.as_ref().unwrap().frame(1), &[6, 7, 8, 9, 10, 11]);
        // No partial directory is left behind, and an existing episode is never replaced.
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 1);
        assert!(matches!(ep.save_atomic(&dir), Err(EpisodeError::Exists { .. })));
    }

    #[test]
    fn streamed_episode_reads_back_like_a_saved_one() {
        let tmp = tempfile::tempdir().unwrap();
        let ep = sample_episode();
        let dir = tmp.path().join("task").join("streamed");
        let mut w = EpisodeWriter::create(&dir, ep.meta.clone(), ep.batch).unwrap();
        assert!(w.partial_dir().exists() && !dir.exists());
        let (chunk, per_query) = (ep.chunk_len(), ep.batch * ep.chunk_len());
        for q in 0..ep.queries {
            let executed = ep.executed.as_ref().unwrap();
            w.append_queries(
                1,
                &ep.actions[q * per_query..(q + 1) * per_query],
                Some(&executed[q * chunk..(q + 1) * chunk]),
                &ep.scalars.as_ref().unwrap()[q..q + 1],
            )
            .unwrap();
        }
        let f = ep.frames.as_ref().unwrap();
        w.append_frames(2, 1, &f.pixels[..6], &f.steps[..1]).unwrap();
        w.append_frames(2, 1, &f.pixels[6..], &f.steps[1..]).unwrap();
        assert!(w.append_frames(1, 2, &f.pixels[..6], &f.steps[..1]).is_err(), "another frame size");
        let bytes = w.finish().unwrap();
        assert_eq!(Episode::load(&dir).unwrap(), ep);
        let on_disk: u64 = fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
        assert_eq!(bytes, on_disk);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = |p: &Path| fs::metadata(p).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode(&dir) & 0o027, 0, "no group write, nothing for others");
            assert_eq!(mode(&dir.join(ACTIONS_FILE)) & 0o137, 0, "not executable, no group write, nothing for others");
        }
    }

    #[test]
    fn episode_without_queries_or_executed_chunks() {
        let tmp = tempfile::tempdir().unwrap();
        let meta = EpisodeMeta::new("pusht", 4, 2, 3, 10.0);
        // Ended before its first check: Q = 0, still an episode.
        let dir = tmp.path().join("empty");
        EpisodeWriter::create(&dir, meta.clone(), 8).unwrap().finish().unwrap();
        let back = Episode::load(&dir).unwrap();
        assert_eq!((back.queries, back.batch, back.executed.is_none()), (0, 8, true));
        // One query without its executed chunk: no executed.npy at all.
        let dir = tmp.path().join("partly");
        let mut w = EpisodeWriter::create(&dir, meta, 2).unwrap();
        w.append_queries(1, &[0.5; 24], Some(&[0.0; 12]), &[]).unwrap();
        w.append_queries(1, &[0.25; 24], None, &[]).unwrap();
        w.finish().unwrap();
        let back = Episode::load(&dir).unwrap();
        assert_eq!((back.queries, back.executed.is_none()), (2, true));
        assert!(!dir.join(EXECUTED_FILE).exists());
        // An abandoned writer leaves nothing.
        let w = EpisodeWriter::create(&tmp.path().join("gone"), EpisodeMeta::new("t", 4, 2, 3, 10.0), 2).unwrap();
        w.abandon();
        assert_eq!(fs::read_dir(tmp.path()).unwrap().count(), 2);
    }

    #[test]
    fn meta_errors_name_the_field() {
        let p = Path::new("x/episode.json");
        let base = r#"{"format": "sentinel.episode.v1", "task": "t", "h": 16, "k": 8, "action_dim": 2, "rate_hz": 10}"#;
        assert!(EpisodeMeta::from_json(base, p).is_ok());
        let cases = [
            (base.replace("\"k\": 8", "\"k\": 16"), "`k`"),
            (base.replace("\"h\": 16", "\"h\": \"16\""), "`h`"),
            (base.replace(", \"rate_hz\": 10", ""), "`rate_hz`"),
            (base.replace("v1", "v9"), "unknown format"),
            (base.replace('}', r#", "scalars": ["a", "b", "c", "d", "e", "f", "g", "h", "i"]}"#), "9 names, at most 8"),
            (base.replace('}', ", \"success\": 1}"), "`success`"),
            (base[..20].to_string(), "malformed JSON"),
        ];
        for (text, needle) in cases {
            let msg = EpisodeMeta::from_json(&text, p).unwrap_err().to_string();
            assert!(msg.contains(needle) && msg.contains("x/episode.json"), "{msg}");
        }
    }

    #[test]
    fn load_reports_bad_arrays() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("ep");
        let mut ep = sample_episode();
        ep.frames = None;
        ep.save_atomic(&dir).unwrap();
        // Wrong dtype.
        write_npy(&dir.join(SCALARS_FILE), &[3, 1], &[1i64, 2, 3]).unwrap();
        let msg = Episode::load(&dir).unwrap_err().to_string();
        assert!(msg.contains("scalars.npy") && msg.contains("dtype"), "{msg}");
        // Wrong shape.
        write_npy(&dir.join(SCALARS_FILE), &[3, 2], &[0.0f32; 6]).unwrap();
        let msg = Episode::load(&dir).unwrap_err().to_string();
        assert!(msg.contains("scalars.npy") && msg.contains("shape"), "{msg}");
        fs::remove_file(dir.join(SCALARS_FILE)).unwrap();
        let msg = Episode::load(&dir).unwrap_err().to_string();
        assert!(msg.contains("scalars.npy") && msg.contains("missing"), "{msg}");
        // NaN in the actions, located.
        ep.actions[12 * 2 + 12 + 5] = f32::NAN;
        ep.scalars = None;
        ep.meta.scalars.clear();
        let dir2 = tmp.path().join("ep2");
        ep.save_atomic(&dir2).unwrap();
        let msg = Episode::load(&dir2).unwrap_err().to_string();
        assert!(msg.contains("actions.npy") && msg.contains("query 1, sample 1, step 1, dim 2"), "{msg}");
        // Empty file.
        fs::write(dir2.join(ACTIONS_FILE), b"").unwrap();
        let msg = Episode::load(&dir2).unwrap_err().to_string();
        assert!(msg.contains("actions.npy") && msg.contains("empty"), "{msg}");
    }

    #[test]
    fn fortran_order_is_reordered() {
        // 2 x 3 array [[0, 1, 2], [3, 4, 5]] stored column-major.
        let f = [0, 3, 1, 4, 2, 5];
        assert_eq!(fortran_to_c(&f, &[2, 3]), vec![0, 1, 2, 3, 4, 5]);
    }
}
