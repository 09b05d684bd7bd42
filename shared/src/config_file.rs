//! Why a TOML file the project reads was refused: `sentineld.toml`, a VLM config, a task file
//! or a calibration file. One error type and one message style for all of them: the file (or
//! what the text is), then the key at fault.
//!
//! The project's config style: a file is serde data (`deny_unknown_fields`); a section whose
//! every key has a default is `#[serde(default)]` with its defaults in `impl Default` (a shipped
//! TOML file that writes them out, `config/sentineld.toml`, is proven equal to them by a test),
//! and only a section with required keys gives its optional keys `default = "fn"`; the data is
//! checked once, at load, and every refusal is a [`ConfigFileError`] whose message names the
//! file and the key.

use std::fmt::Display;
use std::io;
use std::path::{Path, PathBuf};

/// A configuration file that cannot be used. The cause of an I/O error is part of the
/// message, not a `source`: a report that prints the chain would print it twice.
#[derive(Debug, thiserror::Error)]
pub enum ConfigFileError {
    /// The file cannot be read (or, for files the tools write, written).
    #[error("cannot {action} {}: {cause}", path.display())]
    Io {
        /// `"read"` or `"write"`.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: io::Error,
    },
    /// Not valid TOML, an unknown key, or a value of the wrong type (the parser's message
    /// names the key).
    #[error("{source_name}: {message}")]
    Toml {
        /// The file, or what the text is (`preset pusht`, `built-in default`).
        source_name: String,
        /// The parser's message.
        message: String,
    },
    /// A key with an invalid value.
    #[error("{source_name}: key `{key}`: {problem}")]
    Invalid {
        /// The file, or what the text is.
        source_name: String,
        /// The dotted key.
        key: String,
        /// What is wrong with it.
        problem: String,
    },
}

impl ConfigFileError {
    /// `path` could not be read.
    pub fn read(path: &Path, cause: io::Error) -> Self {
        ConfigFileError::Io { action: "read", path: path.to_path_buf(), cause }
    }

    /// `path` could not be written.
    pub fn write(path: &Path, cause: io::Error) -> Self {
        ConfigFileError::Io { action: "write", path: path.to_path_buf(), cause }
    }

    /// The text of `source_name` did not parse; `error` is the parser's message.
    pub fn toml(source_name: impl Into<String>, error: impl Display) -> Self {
        ConfigFileError::Toml { source_name: source_name.into(), message: error.to_string().trim_end().to_string() }
    }

    /// `key` of `source_name` has an invalid value.
    pub fn invalid(source_name: impl Into<String>, key: impl Into<String>, problem: impl Into<String>) -> Self {
        ConfigFileError::Invalid { source_name: source_name.into(), key: key.into(), problem: problem.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_file_and_the_key() {
        let e = ConfigFileError::read(Path::new("/x/a.toml"), io::Error::from(io::ErrorKind::NotFound));
        assert!(e.to_string().starts_with("cannot read /x/a.toml: "), "{e}");
        assert!(std::error::Error::source(&e).is_none(), "the cause is in the message only");
        let e = ConfigFileError::invalid("a.toml", "limits.max_batch", "must be >= 1");
        assert_eq!(e.to_string(), "a.toml: key `limits.max_batch`: must be >= 1");
        let e = ConfigFileError::toml("a.toml", "unknown field `x`\n");
        assert_eq!(e.to_string(), "a.toml: unknown field `x`");
    }
}
