//! Sealing and opening of the frames of an established session: every payload after the
//! handshake ([`crate::noise`]) is `header ‖ ChaCha20-Poly1305(body) ‖ tag`, with the
//! direction's transport key, the header as associated data and the header's counter as the
//! explicit nonce (`0u32 ‖ counter as u64 LE`, Noise's nonce layout). The receiver checks the
//! tag, then that the counter is strictly above the last accepted one, so tampered,
//! injected or replayed frames are rejected, and a lost frame (a noisy serial line) only
//! makes the counter skip. Frame counters start at 1; the body is confidential, the header
//! (version, kind, device, counter, time) is not.

use chacha20poly1305::aead::{AeadInOut, KeyInit};
use chacha20poly1305::ChaCha20Poly1305;

use crate::envelope::{kind_is_authenticated, EnvelopeError, Header, Message, MessageKind};
use crate::messages::DeviceId;

/// Length of the Poly1305 tag on every sealed frame, bytes.
pub const TAG_LEN: usize = 16;

/// Errors of opening sealed frames.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum AuthError {
    /// The envelope inside an authenticated frame could not be read.
    #[error(transparent)]
    Envelope(#[from] EnvelopeError),
    /// A frame kind that must be authenticated came without a session, or a plain
    /// handshake kind arrived inside a session.
    #[error("unexpected unauthenticated frame of kind {kind}")]
    NotAuthenticated {
        /// The kind byte received.
        kind: u8,
    },
    /// The payload is too short to carry a header and a tag.
    #[error("authenticated frame too short ({len} bytes)")]
    TooShort {
        /// Payload length, bytes.
        len: usize,
    },
    /// The tag does not verify: the frame was tampered with or injected.
    #[error("bad authentication tag on frame #{counter} (tampered or injected)")]
    BadTag {
        /// The counter the (untrusted) header claims.
        counter: u64,
    },
    /// The counter is not above the last accepted one: a replayed or reordered frame.
    #[error("replayed frame #{counter} (last accepted #{last})")]
    Replayed {
        /// The counter of the rejected frame.
        counter: u64,
        /// The last accepted counter.
        last: u64,
    },
    /// An authentic frame names another device than this session's.
    #[error("frame for device {got} on the session of device {expected}")]
    WrongDevice {
        /// This session's device.
        expected: DeviceId,
        /// The device in the frame.
        got: DeviceId,
    },
    /// The per-direction counter would wrap (2^64 frames); the session must be renewed.
    #[error("frame counter exhausted")]
    CounterExhausted,
}

fn nonce(counter: u64) -> chacha20poly1305::Nonce {
    let mut n = [0u8; 12];
    n[4..].copy_from_slice(&counter.to_le_bytes());
    n.into()
}

/// Seals outgoing messages of one direction: header with the next counter, body, tag.
#[derive(Clone)]
pub struct Sealer {
    cipher: ChaCha20Poly1305,
    device: DeviceId,
    next_counter: u64,
}

impl std::fmt::Debug for Sealer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Sealer(device {}, next #{}, key <redacted>)",
            self.device, self.next_counter
        )
    }
}

impl Sealer {
    /// A sealer with direction key `key` for `device`; the first frame gets counter 1.
    pub fn new(key: [u8; 32], device: DeviceId) -> Self {
        Self::starting_at(key, device, 1)
    }

    /// A sealer whose next frame carries `next_counter` (tests, size estimates of long
    /// sessions).
    pub fn starting_at(key: [u8; 32], device: DeviceId, next_counter: u64) -> Self {
        Self {
            cipher: ChaCha20Poly1305::new(&key.into()),
            device,
            next_counter,
        }
    }

    /// The counter the next sealed frame will carry.
    pub fn next_counter(&self) -> u64 {
        self.next_counter
    }

    /// Encodes `message` as an authenticated payload (frame it with
    /// [`crate::framing::encode_frame`]).
    pub fn seal(&mut self, message: &Message) -> Result<Vec<u8>, AuthError> {
        let counter = self.next_counter;
        self.next_counter = counter.checked_add(1).ok_or(AuthError::CounterExhausted)?;
        let mut payload = Vec::with_capacity(64);
        Header::for_message(message, self.device, counter).encode(&mut payload)?;
        let header_len = payload.len();
        message.encode_body(&mut payload)?;
        let (header, body) = payload.split_at_mut(header_len);
        let tag = self
            .cipher
            .encrypt_inout_detached(&nonce(counter), header, body.into())
            .map_err(|_| AuthError::CounterExhausted)?;
        payload.extend_from_slice(tag.as_slice());
        Ok(payload)
    }
}

/// Opens incoming authenticated payloads of one direction: checks tag, device and counter.
#[derive(Clone)]
pub struct Opener {
    cipher: ChaCha20Poly1305,
    device: DeviceId,
    last_counter: u64,
}

impl std::fmt::Debug for Opener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Opener(device {}, last #{}, key <redacted>)",
            self.device, self.last_counter
        )
    }
}

impl Opener {
    /// An opener with direction key `key` for `device`; accepts counters from 1.
    pub fn new(key: [u8; 32], device: DeviceId) -> Self {
        Self {
            cipher: ChaCha20Poly1305::new(&key.into()),
            device,
            last_counter: 0,
        }
    }

    /// The last accepted counter (0 before the first frame).
    pub fn last_counter(&self) -> u64 {
        self.last_counter
    }

    /// Verifies and decodes one payload. An authentic frame of a kind unknown to this build
    /// advances the counter and returns `Envelope(UnknownKind)` (skip it); every other error
    /// leaves the state untouched.
    pub fn open(&mut self, payload: &[u8]) -> Result<(Header, Message), AuthError> {
        let (header, rest) = Header::decode(payload)?;
        if !kind_is_authenticated(header.kind) {
            return Err(AuthError::NotAuthenticated { kind: header.kind });
        }
        let header_len = payload.len() - rest.len();
        if payload.len() < header_len + TAG_LEN {
            return Err(AuthError::TooShort { len: payload.len() });
        }
        let (sealed, received_tag) = payload.split_at(payload.len() - TAG_LEN);
        let (header_bytes, ciphertext) = sealed.split_at(header_len);
        let mut body = ciphertext.to_vec();
        let tag = chacha20poly1305::Tag::try_from(received_tag)
            .map_err(|_| AuthError::TooShort { len: payload.len() })?;
        if self
            .cipher
            .decrypt_inout_detached(
                &nonce(header.counter),
                header_bytes,
                body.as_mut_slice().into(),
                &tag,
            )
            .is_err()
        {
            return Err(AuthError::BadTag {
                counter: header.counter,
            });
        }
        if header.device != self.device {
            return Err(AuthError::WrongDevice {
                expected: self.device,
                got: header.device,
            });
        }
        if header.counter <= self.last_counter {
            return Err(AuthError::Replayed {
                counter: header.counter,
                last: self.last_counter,
            });
        }
        self.last_counter = header.counter;
        let kind = MessageKind::from_u8(header.kind).ok_or(AuthError::Envelope(
            EnvelopeError::UnknownKind { kind: header.kind },
        ))?;
        Ok((header, Message::decode_body(kind, &body)?))
    }
}

/// Opens one sealed payload with a direction key and no counter history: for a holder of
/// the session keys (the simulator's key log, which lets its wire tap read the stream),
/// never for a receiver, which must keep the replay check of [`Opener`].
pub fn unseal(key: &[u8; 32], payload: &[u8]) -> Result<(Header, Message), AuthError> {
    let (header, _) = Header::decode(payload)?;
    Opener::new(*key, header.device).open(payload)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{Ack, Bye};

    const E2H: [u8; 32] = [9; 32];
    const H2E: [u8; 32] = [10; 32];

    fn pair() -> (Sealer, Opener) {
        (Sealer::new(E2H, 5), Opener::new(E2H, 5))
    }

    fn ack(seq: u64) -> Message {
        Message::Ack(Ack {
            seq,
            host_time_us: 1000 + seq,
        })
    }

    #[test]
    fn sealed_frames_open_in_order_and_bodies_are_encrypted() {
        let (mut s, mut o) = pair();
        for seq in 0..5 {
            let p = s.seal(&ack(seq)).unwrap();
            let (h, m) = o.open(&p).unwrap();
            assert_eq!(m, ack(seq));
            assert_eq!(h.counter, seq + 1);
        }
        let reason = "a very recognisable plaintext";
        let p = s
            .seal(&Message::Bye(Bye {
                reason: reason.into(),
            }))
            .unwrap();
        assert!(!p.windows(reason.len()).any(|w| w == reason.as_bytes()));
    }

    #[test]
    fn replay_tamper_and_lost_frames() {
        let (mut s, mut o) = pair();
        let first = s.seal(&ack(1)).unwrap();
        let lost = s.seal(&ack(2)).unwrap();
        let third = s.seal(&ack(3)).unwrap();
        o.open(&first).unwrap();
        assert_eq!(
            o.open(&first),
            Err(AuthError::Replayed {
                counter: 1,
                last: 1
            })
        );
        let mut tampered = third.clone();
        let body_at = tampered.len() - TAG_LEN - 1;
        tampered[body_at] ^= 1;
        assert!(matches!(o.open(&tampered), Err(AuthError::BadTag { .. })));
        // A header changed (the counter is the nonce, the header the associated data).
        let mut moved = third.clone();
        moved[3] ^= 1;
        assert!(o.open(&moved).is_err());
        // The genuine frame opens after the rejected ones, although #2 was lost.
        assert_eq!(o.open(&third).unwrap().1, ack(3));
        drop(lost);
    }

    #[test]
    fn other_key_or_direction_is_rejected() {
        let mut s = Sealer::new(E2H, 5);
        let mut reflected = Opener::new(H2E, 5);
        let p = s.seal(&Message::Bye(Bye { reason: "x".into() })).unwrap();
        assert!(matches!(reflected.open(&p), Err(AuthError::BadTag { .. })));
        let sealer = Sealer::new([0xab; 32], 1);
        assert!(!format!("{sealer:?}").contains("171"), "{sealer:?}");
    }
}
