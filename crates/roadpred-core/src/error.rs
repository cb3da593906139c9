//! The one error type of the core crate.

use std::fmt;

/// What went wrong. New kinds may be added, so match with a wildcard arm.
#[non_exhaustive]
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ErrorKind {
    /// Array arguments disagree in length or a CSR offset array is malformed.
    InvalidInput,
    /// A node or edge index is out of range.
    IndexOutOfRange,
    /// A coordinate or length is NaN, infinite or negative where it must not be.
    InvalidValue,
    /// A file could not be read or written.
    Io,
    /// A file is not in the expected format, is truncated, or has the wrong version.
    Format,
    /// A saved artifact does not belong to the network it is used with.
    Mismatch,
}

/// An error with its kind and a message that names the offending argument or value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Error {
    pub kind: ErrorKind,
    pub message: String,
}

impl Error {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Error {}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::new(ErrorKind::Io, e.to_string())
    }
}

pub type Result<T> = std::result::Result<T, Error>;
