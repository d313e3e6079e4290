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
    #[error("tensor computation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, Error>;
