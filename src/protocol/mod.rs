//! MRD (ISMRMRD) streaming protocol: the message codec, the mapping from MRD
//! images to organflow volumes, one session per TCP connection, and the server.
//!
//! A session decodes images into frames, hands them to a [`FrameConsumer`] (the
//! streaming pipeline in `organflow serve`, a recorder in tests) and replies to
//! the client with each frame record, then the summary.

pub mod image;
pub mod message;
pub mod server;
pub mod session;

pub use image::{grid_from_header, image_from_mrd, mrd_from_volume, set_header_geometry, TICK_S};
pub use message::{read_message, write_message, DataType, ImageHeader, Limits, Message, MrdImage};
pub use server::{Server, ServerConfig};
pub use session::{run_session, FrameConsumer, SessionConfig, SessionFrame, SessionReport};

/// Errors of reading the MRD stream; each ends the session.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// The socket failed.
    #[error("connection error: {0}")]
    Io(std::io::Error),
    /// The client closed the connection in the middle of a message.
    #[error("truncated stream: {what}")]
    Truncated {
        /// What was being read.
        what: String,
    },
    /// No byte arrived within the read timeout.
    #[error("read timeout while waiting for {what}")]
    Timeout {
        /// What was being read.
        what: String,
    },
    /// A message id outside the supported set.
    #[error("unknown MRD message id {0}")]
    UnknownMessage(u16),
    /// A length from the stream over its bound.
    #[error("{what} length {len} exceeds the limit {max}")]
    TooLarge {
        /// Which length.
        what: String,
        /// Announced length.
        len: u64,
        /// Bound.
        max: u64,
    },
    /// An image `data_type` that is not an MRD type (its data size is unknown).
    #[error("unknown MRD image data_type {0}")]
    UnknownDataType(u16),
}

// By hand, not `#[from]` (which would also make it the error's source): the
// message already holds it, and an error chain would print it twice.
impl From<std::io::Error> for ProtocolError {
    fn from(e: std::io::Error) -> Self {
        ProtocolError::Io(e)
    }
}
