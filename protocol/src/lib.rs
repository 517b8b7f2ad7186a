//! The wire contract between camera boxes (`edge`) and the site office (`host`).
//!
//! Plain-data messages ([`messages`]), their versioned envelope, COBS + CRC framing with a
//! sans-IO streaming decoder, per-device authentication, and (feature `link`) the TCP and
//! serial transports that carry the frames. [`time`] holds the clock seam.

pub mod messages;
pub mod time;

pub use messages::*;

/// Version of the wire protocol spoken by this build; sent in `Hello` and in every envelope.
pub const PROTOCOL_VERSION: u8 = 1;
