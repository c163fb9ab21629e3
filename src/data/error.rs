//! The error of every reader of user data: which file, optionally which line, what is wrong.

use std::path::{Path, PathBuf};

/// An error in user data: which file, optionally which line, and what is wrong.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}: {msg}", location(.path, .line))]
pub struct DataError {
    pub path: PathBuf,
    /// 1-based line number, where one line is at fault.
    pub line: Option<usize>,
    pub msg: String,
}

impl DataError {
    pub fn new(path: &Path, msg: impl Into<String>) -> DataError {
        DataError {
            path: path.to_path_buf(),
            line: None,
            msg: msg.into(),
        }
    }

    pub fn at_line(path: &Path, line: usize, msg: impl Into<String>) -> DataError {
        DataError {
            path: path.to_path_buf(),
            line: Some(line),
            msg: msg.into(),
        }
    }

    pub(crate) fn io(path: &Path, what: &str, e: &std::io::Error) -> DataError {
        let why = match e.kind() {
            std::io::ErrorKind::NotFound => "no such file or folder".to_string(),
            _ => e.to_string(),
        };
        DataError::new(path, format!("{what}: {why}"))
    }
}

/// `path` or `path:line`, as compilers print them.
fn location(path: &Path, line: &Option<usize>) -> String {
    match line {
        Some(l) => format!("{}:{l}", path.display()),
        None => path.display().to_string(),
    }
}
