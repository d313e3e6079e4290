//! Typed errors of the library. Each variant says what failed and where, so
//! the CLI can print it and the server can map it to a status code.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("bad config {origin}: {message}")]
    Config { origin: String, message: String },
    #[error(
        "model `{0}` is neither a checkpoint folder nor a preset name (presets: tiny, trackvla-7b)"
    )]
    UnknownModel(String),
    #[error("tensor `{name}` is missing from {file}")]
    MissingTensor { name: String, file: String },
    #[error("tensor `{name}` in {file} has shape {actual:?}, expected {expected:?}")]
    TensorShape {
        name: String,
        file: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },
    #[error("cannot load weights from {file}: {message}")]
    Weights { file: String, message: String },
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("cannot decode image: {0}")]
    Image(String),
    #[error("image is {width}x{height}; the limit is {max}x{max} and at least {min}x{min}")]
    ImageSize {
        width: u32,
        height: u32,
        min: u32,
        max: u32,
    },
    #[error(
        "image is {width}x{height} = {} pixels, more than the limit of {max_pixels}; \
         send a smaller frame (640x480 is plenty: the model sees 224x224)",
        u64::from(*.width) * u64::from(*.height)
    )]
    ImagePixels {
        width: u32,
        height: u32,
        max_pixels: u64,
    },
    #[error(
        "image is {width}x{height}, its long side over {max_aspect} times its short side; \
         send a camera frame (4:3 or 16:9), not a strip"
    )]
    ImageAspect {
        width: u32,
        height: u32,
        max_aspect: f64,
    },
    #[error("prompt has {tokens} tokens, more than the context of {limit}")]
    PromptTooLong { tokens: usize, limit: usize },
    #[error("the {what} is {bytes} bytes; the limit is {max}")]
    TextTooLong {
        /// `instruction` or `question`.
        what: &'static str,
        bytes: usize,
        max: usize,
    },
    #[error("the {what} must not contain the tokenizer's special token {token:?}")]
    SpecialToken {
        /// `instruction` or `question`.
        what: &'static str,
        /// The special or added token found in the text, as written there.
        token: String,
    },
    #[error("the deadline passed {stage}")]
    DeadlineExceeded {
        /// Where the work stopped, e.g. `after the LLM`.
        stage: &'static str,
    },
    #[error("invalid input: {0}")]
    Invalid(String),
    #[error("this checkpoint has no action head; it can answer questions but not track")]
    NoActionHead,
    #[error("simulator: {0}")]
    Sim(String),
    #[error("no CUDA driver/device found: {0}")]
    NoCuda(String),
    /// The GPU had no memory left for this request (the server answers 503:
    /// the next, or a smaller batch, may fit).
    #[error("the GPU is out of memory: {0}")]
    DeviceOutOfMemory(String),
    #[error("tensor computation failed: {0}")]
    Candle(#[source] candle_core::Error),
}

impl From<candle_core::Error> for Error {
    /// A device allocation failure becomes [`Error::DeviceOutOfMemory`]; every
    /// other candle error stays [`Error::Candle`]. CUDA errors reach candle as
    /// boxed driver / cuBLAS errors, so they are told apart by the status names
    /// those libraries print (`CUDA_ERROR_OUT_OF_MEMORY`,
    /// `CUBLAS_STATUS_ALLOC_FAILED`), which a CPU error never contains.
    fn from(e: candle_core::Error) -> Self {
        let text = candle_message(&e);
        if is_out_of_memory(&text) {
            Error::DeviceOutOfMemory(text)
        } else {
            Error::Candle(e)
        }
    }
}

/// A candle error's message without the backtrace candle appends when
/// `RUST_BACKTRACE` is set (for messages meant for a person).
pub fn candle_message(e: &candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } => candle_message(inner),
        e => e.to_string(),
    }
}

/// Whether a candle error's text is a device out-of-memory report.
fn is_out_of_memory(text: &str) -> bool {
    [
        "CUDA_ERROR_OUT_OF_MEMORY",
        "CUBLAS_STATUS_ALLOC_FAILED",
        "out of memory",
    ]
    .iter()
    .any(|k| text.contains(k))
}

pub type Result<T> = std::result::Result<T, Error>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_out_of_memory_is_told_apart_from_other_candle_errors() {
        let oom = candle_core::Error::Msg(
            "DriverError(CUDA_ERROR_OUT_OF_MEMORY, \"out of memory\")".into(),
        );
        assert!(matches!(Error::from(oom), Error::DeviceOutOfMemory(_)));
        let cublas = candle_core::Error::Msg("cublas: CUBLAS_STATUS_ALLOC_FAILED".into());
        assert!(matches!(Error::from(cublas), Error::DeviceOutOfMemory(_)));
        let shape = candle_core::Error::Msg("shape mismatch in matmul".into());
        assert!(matches!(Error::from(shape), Error::Candle(_)));
    }

    #[test]
    fn device_out_of_memory_is_a_503_with_retry_after() {
        let api = crate::server::ApiError::from(Error::DeviceOutOfMemory(
            "CUDA_ERROR_OUT_OF_MEMORY".into(),
        ));
        assert_eq!(api.status, axum::http::StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(api.code, "device_out_of_memory");
        assert_eq!(api.retry_after_s, Some(1));
        // Through the engine's error type as well (how routes receive it).
        let api = crate::server::ApiError::from(crate::engine::EngineError::Model(
            Error::DeviceOutOfMemory("x".into()),
        ));
        assert_eq!(api.status, axum::http::StatusCode::SERVICE_UNAVAILABLE);
    }
}
