//! The envelope: every frame payload is a [`Header`] followed by one message body (and, after
//! the handshake, a 16-byte authentication tag, see [`crate::auth`]).
//!
//! Header layout (postcard, frozen for every protocol version):
//!
//! ```text
//! +---------+------+---------------+----------------+----------------+
//! | version | kind | device        | counter        | time_us        |
//! | u8      | u8   | varint u16    | varint u64     | varint u64     |
//! | 1 B     | 1 B  | 1–3 B         | 1–10 B         | 1–10 B         |
//! +---------+------+---------------+----------------+----------------+
//! ```
//!
//! `counter` is the per-session, per-direction frame counter (0 for unauthenticated
//! handshake frames, then 1, 2, … strictly increasing); `time_us` repeats the message's own
//! timestamp (send time) or is 0 for messages without one, so a router can order frames
//! without decoding bodies — except for `FrameReport`, the one message whose size is
//! budgeted: its capture time travels only in the body and the header says 0 (7 bytes saved
//! on every report; see [`Header::for_message`]).

use serde::{Deserialize, Serialize};

use crate::messages::{
    Ack, Bye, Delivery, Denied, DeviceId, ElementEvidence, ElementRegions, FrameReport, Health,
    Hello, NoiseMessage, Welcome,
};
use crate::PROTOCOL_VERSION;

/// Oldest envelope version this build still reads.
/// Protocol 3 replaced the shared-key handshake: older peers cannot open a session.
pub const MIN_PROTOCOL_VERSION: u8 = 3;

/// Errors decoding an envelope.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum EnvelopeError {
    /// The header itself could not be decoded (too short or malformed varints).
    #[error("malformed envelope header: {detail}")]
    BadHeader {
        /// What postcard reported.
        detail: String,
    },
    /// The peer speaks an envelope version older than this build reads.
    #[error("unsupported protocol version {version} (this build reads {min}..)")]
    UnsupportedVersion {
        /// The version byte received.
        version: u8,
        /// [`MIN_PROTOCOL_VERSION`].
        min: u8,
    },
    /// The kind tag is not one this build knows (a newer peer's message); skip it.
    #[error("unknown message kind {kind}")]
    UnknownKind {
        /// The kind byte received.
        kind: u8,
    },
    /// The body did not decode as the message its kind announces.
    #[error("malformed {kind:?} body: {detail}")]
    BadBody {
        /// The announced kind.
        kind: MessageKind,
        /// What postcard reported.
        detail: String,
    },
    /// Encoding failed (cannot happen for in-memory data short of allocation failure).
    #[error("cannot encode message: {detail}")]
    Encode {
        /// What postcard reported.
        detail: String,
    },
}

/// The message kind tag, first byte after the version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageKind {
    /// [`Hello`]: only inside `HandshakeFinish` since protocol 3 (kinds 2, 3 and 5, the
    /// shared-key handshake's Challenge, Proof and Refused, are retired).
    Hello = 1,
    /// [`Welcome`], host → edge, first sealed frame.
    Welcome = 4,
    /// [`NoiseMessage`] `-> e, es`, box → host (no tag).
    HandshakeInit = 6,
    /// [`NoiseMessage`] `<- e, ee`, host → box (no tag).
    HandshakeResponse = 7,
    /// [`NoiseMessage`] `-> s, se` with the Hello, box → host (no tag).
    HandshakeFinish = 8,
    /// [`Denied`], host → box, sealed.
    Denied = 9,
    /// [`FrameReport`], edge → host.
    FrameReport = 16,
    /// [`Health`], edge → host.
    Health = 17,
    /// [`Ack`], host → edge.
    Ack = 18,
    // 19 is reserved: it was `Config` (host → edge run-time settings), removed because no
    // host ever sent it and a box's settings come from the site file (`site::box_part`).
    // A frame of kind 19 is an unknown kind (counted and skipped); the number is never reused.
    /// [`Bye`], either way.
    Bye = 20,
    /// [`Delivery`], edge → host (protocol version 2).
    Delivery = 21,
    /// [`ElementRegions`], host → edge: where each design element is in a camera's image.
    ElementRegions = 22,
    /// [`ElementEvidence`], edge → host: built fraction per element from one pass.
    ElementEvidence = 23,
}

impl MessageKind {
    /// The kind for a tag byte, `None` if unknown to this build.
    pub fn from_u8(tag: u8) -> Option<Self> {
        Some(match tag {
            1 => Self::Hello,
            4 => Self::Welcome,
            6 => Self::HandshakeInit,
            7 => Self::HandshakeResponse,
            8 => Self::HandshakeFinish,
            9 => Self::Denied,
            16 => Self::FrameReport,
            17 => Self::Health,
            18 => Self::Ack,
            20 => Self::Bye,
            21 => Self::Delivery,
            22 => Self::ElementRegions,
            23 => Self::ElementEvidence,
            _ => return None,
        })
    }

    /// Whether frames of this kind are sealed (carry a tag). Only the Noise handshake
    /// messages (and a protocol-2 box's plain Hello) travel without one; every unknown
    /// (future) kind is sealed, so a reader can always strip the tag before skipping it.
    pub fn is_authenticated(self) -> bool {
        !matches!(
            self,
            Self::Hello | Self::HandshakeInit | Self::HandshakeResponse | Self::HandshakeFinish
        )
    }
}

/// Whether a raw kind byte carries a tag (unknown kinds do; see
/// [`MessageKind::is_authenticated`]).
pub fn kind_is_authenticated(tag: u8) -> bool {
    MessageKind::from_u8(tag).is_none_or(MessageKind::is_authenticated)
}

/// The envelope header in front of every message body.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// Envelope/protocol version of the writer ([`PROTOCOL_VERSION`]).
    pub version: u8,
    /// Raw kind tag ([`MessageKind`] as u8; may be unknown to this reader).
    pub kind: u8,
    /// Sending device (for host → edge frames: the device addressed).
    pub device: DeviceId,
    /// Per-session, per-direction frame counter (replay protection).
    pub counter: u64,
    /// The message's own timestamp, UTC µs, or 0 if it has none.
    pub time_us: u64,
}

/// One message of any kind. (Not boxed: a Hello exists once per session, and plain
/// variants keep matching simple for every user.)
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// Edge introduces itself (inside `HandshakeFinish`).
    Hello(Hello),
    /// Host accepts the session.
    Welcome(Welcome),
    /// Noise message 1, box → host.
    HandshakeInit(NoiseMessage),
    /// Noise message 2, host → box.
    HandshakeResponse(NoiseMessage),
    /// Noise message 3 (carries the Hello), box → host.
    HandshakeFinish(NoiseMessage),
    /// Host refuses the box (sealed).
    Denied(Denied),
    /// What one camera saw in one frame.
    FrameReport(FrameReport),
    /// Box health, every second.
    Health(Health),
    /// Cumulative acknowledgement.
    Ack(Ack),
    /// Orderly end of the session.
    Bye(Bye),
    /// State of the box's report store (gaps that will never be filled).
    Delivery(Delivery),
    /// Where the design elements are in one camera's image (host → box).
    ElementRegions(ElementRegions),
    /// One evidence pass of one camera (box → host).
    ElementEvidence(ElementEvidence),
}

impl Message {
    /// The kind tag of this message.
    pub fn kind(&self) -> MessageKind {
        match self {
            Self::Hello(_) => MessageKind::Hello,
            Self::Welcome(_) => MessageKind::Welcome,
            Self::HandshakeInit(_) => MessageKind::HandshakeInit,
            Self::HandshakeResponse(_) => MessageKind::HandshakeResponse,
            Self::HandshakeFinish(_) => MessageKind::HandshakeFinish,
            Self::Denied(_) => MessageKind::Denied,
            Self::FrameReport(_) => MessageKind::FrameReport,
            Self::Health(_) => MessageKind::Health,
            Self::Ack(_) => MessageKind::Ack,
            Self::Bye(_) => MessageKind::Bye,
            Self::Delivery(_) => MessageKind::Delivery,
            Self::ElementRegions(_) => MessageKind::ElementRegions,
            Self::ElementEvidence(_) => MessageKind::ElementEvidence,
        }
    }

    /// The message's own timestamp (UTC µs) if it has one; repeated in the header.
    pub fn time_us(&self) -> Option<u64> {
        match self {
            Self::Hello(m) => Some(m.time_us),
            Self::Welcome(m) => Some(m.host_time_us),
            Self::FrameReport(m) => Some(m.capture_time_us),
            Self::Health(m) => Some(m.time_us),
            Self::Ack(m) => Some(m.host_time_us),
            Self::Delivery(m) => Some(m.time_us),
            Self::ElementRegions(m) => Some(m.time_us),
            Self::ElementEvidence(m) => Some(m.time_us),
            Self::HandshakeInit(_)
            | Self::HandshakeResponse(_)
            | Self::HandshakeFinish(_)
            | Self::Denied(_)
            | Self::Bye(_) => None,
        }
    }

    /// Appends the postcard body (no header) to `out`.
    pub fn encode_body(&self, out: &mut Vec<u8>) -> Result<(), EnvelopeError> {
        fn put<T: Serialize>(value: &T, out: &mut Vec<u8>) -> Result<(), EnvelopeError> {
            let bytes = postcard::to_allocvec(value).map_err(|e| EnvelopeError::Encode {
                detail: e.to_string(),
            })?;
            out.extend_from_slice(&bytes);
            Ok(())
        }
        match self {
            Self::Hello(m) => put(m, out),
            Self::Welcome(m) => put(m, out),
            Self::HandshakeInit(m) | Self::HandshakeResponse(m) | Self::HandshakeFinish(m) => {
                put(m, out)
            }
            Self::Denied(m) => put(m, out),
            Self::FrameReport(m) => put(m, out),
            Self::Health(m) => put(m, out),
            Self::Ack(m) => put(m, out),
            Self::Bye(m) => put(m, out),
            Self::Delivery(m) => put(m, out),
            Self::ElementRegions(m) => put(m, out),
            Self::ElementEvidence(m) => put(m, out),
        }
    }

    /// Decodes a body of `kind`, ignoring trailing bytes (fields appended by a newer peer).
    pub fn decode_body(kind: MessageKind, body: &[u8]) -> Result<Self, EnvelopeError> {
        fn take<'a, T: Deserialize<'a>>(
            kind: MessageKind,
            body: &'a [u8],
        ) -> Result<T, EnvelopeError> {
            postcard::take_from_bytes::<T>(body)
                .map(|(value, _newer_fields)| value)
                .map_err(|e| EnvelopeError::BadBody {
                    kind,
                    detail: e.to_string(),
                })
        }
        Ok(match kind {
            MessageKind::Hello => Self::Hello(take(kind, body)?),
            MessageKind::Welcome => Self::Welcome(take(kind, body)?),
            MessageKind::HandshakeInit => Self::HandshakeInit(take(kind, body)?),
            MessageKind::HandshakeResponse => Self::HandshakeResponse(take(kind, body)?),
            MessageKind::HandshakeFinish => Self::HandshakeFinish(take(kind, body)?),
            MessageKind::Denied => Self::Denied(take(kind, body)?),
            // Protocol-3 bodies lack the appended appearance (evolution rule 2).
            MessageKind::FrameReport => Self::FrameReport(
                FrameReport::take_from_bytes(body)
                    .map(|(value, _newer_fields)| value)
                    .map_err(|e| EnvelopeError::BadBody {
                        kind,
                        detail: e.to_string(),
                    })?,
            ),
            MessageKind::Health => Self::Health(take(kind, body)?),
            MessageKind::Ack => Self::Ack(take(kind, body)?),
            MessageKind::Bye => Self::Bye(take(kind, body)?),
            MessageKind::Delivery => Self::Delivery(take(kind, body)?),
            MessageKind::ElementRegions => Self::ElementRegions(take(kind, body)?),
            MessageKind::ElementEvidence => Self::ElementEvidence(take(kind, body)?),
        })
    }
}

impl Header {
    /// The header this build writes for `message` from/to `device` with frame `counter`.
    pub fn for_message(message: &Message, device: DeviceId, counter: u64) -> Self {
        Self {
            version: PROTOCOL_VERSION,
            kind: message.kind() as u8,
            device,
            counter,
            time_us: match message {
                // The capture time is in the body; repeating it would cost 8 bytes a report.
                Message::FrameReport(_) => 0,
                _ => message.time_us().unwrap_or(0),
            },
        }
    }

    /// Appends the header bytes to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), EnvelopeError> {
        let bytes = postcard::to_allocvec(self).map_err(|e| EnvelopeError::Encode {
            detail: e.to_string(),
        })?;
        out.extend_from_slice(&bytes);
        Ok(())
    }

    /// Decodes the header at the start of `payload`; returns it and the rest (the body).
    /// Checks the version; does not look at the kind.
    pub fn decode(payload: &[u8]) -> Result<(Self, &[u8]), EnvelopeError> {
        let (header, rest) =
            postcard::take_from_bytes::<Header>(payload).map_err(|e| EnvelopeError::BadHeader {
                detail: e.to_string(),
            })?;
        if header.version < MIN_PROTOCOL_VERSION {
            return Err(EnvelopeError::UnsupportedVersion {
                version: header.version,
                min: MIN_PROTOCOL_VERSION,
            });
        }
        Ok((header, rest))
    }
}

/// Encodes header + body of an unauthenticated frame payload (no tag).
pub fn encode_plain(
    message: &Message,
    device: DeviceId,
    counter: u64,
) -> Result<Vec<u8>, EnvelopeError> {
    let mut out = Vec::with_capacity(64);
    Header::for_message(message, device, counter).encode(&mut out)?;
    message.encode_body(&mut out)?;
    Ok(out)
}

/// Decodes header + body of a payload that carries no tag (or whose tag was already removed).
pub fn decode_plain(payload: &[u8]) -> Result<(Header, Message), EnvelopeError> {
    let (header, body) = Header::decode(payload)?;
    let kind = MessageKind::from_u8(header.kind)
        .ok_or(EnvelopeError::UnknownKind { kind: header.kind })?;
    Ok((header, Message::decode_body(kind, body)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;

    fn report() -> FrameReport {
        FrameReport {
            seq: 7,
            camera: CameraKind::Ir,
            capture_time_us: 1_765_000_000_000_000,
            detections: vec![Detection {
                class: 2,
                score: 200,
                bbox: QBox([1, 2, 65535, 40000]),
            }],
            heat_spots: vec![],
            mask: MaskStats {
                gvi_e4: 1200,
                soi_e4: 3000,
            },
            site_from_rig: None,
            appearance: Vec::new(),
        }
    }

    #[test]
    fn plain_round_trip_keeps_header_and_body() {
        let msg = Message::FrameReport(report());
        let bytes = encode_plain(&msg, 300, 9).unwrap();
        let (header, back) = decode_plain(&bytes).unwrap();
        assert_eq!(back, msg);
        assert_eq!(header.device, 300);
        assert_eq!(header.counter, 9);
        assert_eq!(
            header.time_us, 0,
            "a report's capture time travels only in its body"
        );
        assert_eq!(header.kind, MessageKind::FrameReport as u8);
        let health = Message::Ack(Ack {
            seq: 3,
            host_time_us: 42,
        });
        let (header, _) = decode_plain(&encode_plain(&health, 300, 10).unwrap()).unwrap();
        assert_eq!(header.time_us, 42, "other messages repeat their timestamp");
    }

    #[test]
    fn every_kind_byte_round_trips_and_unknown_is_reported() {
        for tag in 0..=255u8 {
            match MessageKind::from_u8(tag) {
                Some(kind) => assert_eq!(kind as u8, tag),
                None => assert!(kind_is_authenticated(tag)),
            }
        }
        let mut bytes = encode_plain(&Message::Bye(Bye { reason: "x".into() }), 1, 1).unwrap();
        bytes[1] = 99;
        assert_eq!(
            decode_plain(&bytes),
            Err(EnvelopeError::UnknownKind { kind: 99 })
        );
    }

    #[test]
    fn reserved_kinds_are_unknown() {
        // 19 was Config; 2, 3, 5 the shared-key handshake. Reserved, never reused (rule 6).
        for tag in [2u8, 3, 5, 19] {
            assert_eq!(MessageKind::from_u8(tag), None, "kind {tag} is reserved");
            let mut bytes = encode_plain(&Message::Bye(Bye { reason: "x".into() }), 1, 1).unwrap();
            bytes[1] = tag;
            assert_eq!(
                decode_plain(&bytes),
                Err(EnvelopeError::UnknownKind { kind: tag })
            );
        }
    }

    #[test]
    fn version_zero_is_refused() {
        let mut bytes = encode_plain(&Message::Bye(Bye { reason: "x".into() }), 1, 1).unwrap();
        bytes[0] = 0;
        assert!(matches!(
            decode_plain(&bytes),
            Err(EnvelopeError::UnsupportedVersion { version: 0, .. })
        ));
    }

    #[test]
    fn detection_and_heat_spot_are_fixed_width() {
        let d = Detection {
            class: 255,
            score: 255,
            bbox: QBox([65535; 4]),
        };
        assert_eq!(postcard::to_allocvec(&d).unwrap().len(), 10);
        let h = HeatSpot {
            bbox: QBox([65535; 4]),
            centroid: QPoint([65535; 2]),
            peak_centi_c: -30000,
            mean_centi_c: 30000,
        };
        assert_eq!(postcard::to_allocvec(&h).unwrap().len(), 16);
        let json = serde_json::to_string(&d).unwrap();
        assert!(json.contains("[65535,65535,65535,65535]"), "{json}");
        let back: Detection = serde_json::from_str(&json).unwrap();
        assert_eq!(back, d);
    }
}
