use std::path::PathBuf;

/// What went wrong with a bag. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a readable bag: {why}")]
    NotABag { path: PathBuf, why: String },
    #[error("{path}: corrupt or truncated MCAP near byte {offset} of {size}: {why}")]
    Corrupt {
        path: PathBuf,
        offset: u64,
        size: u64,
        why: String,
    },
    #[error("{path}: bad metadata.yaml: {why}")]
    Metadata { path: PathBuf, why: String },
    #[error("{path}: writing MCAP failed: {why}")]
    Write { path: PathBuf, why: String },
    #[error("{path}: topic {topic} has type {actual}, not {expected}")]
    TypeMismatch {
        path: PathBuf,
        topic: String,
        expected: String,
        actual: String,
    },
    #[error("{path}: message on {topic} at {log_time} ns: {source}")]
    Decode {
        path: PathBuf,
        topic: String,
        log_time: u64,
        source: defnet_msgs::CdrError,
    },
}

impl BagError {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        BagError::Io {
            path: path.into(),
            source,
        }
    }
}
