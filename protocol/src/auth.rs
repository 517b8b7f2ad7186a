//! Authentication: per-device 32-byte keys, the HMAC-SHA256 challenge–response handshake
//! transcript, per-session key derivation, and sealing/opening of authenticated frames
//! (truncated HMAC tag + strictly increasing per-direction counter). Sans-IO: the async
//! session on top lives in `session` (feature `link`).
//!
//! Handshake (K = the device key from the site config, H = SHA-256, nonces 32 random bytes):
//!
//! ```text
//! edge                                             host
//!  | Hello (plain, counter 0)           ------------> |  looks up K for hello.device
//!  | <------------ Challenge{host_nonce} (plain)      |
//!  | Proof{edge_nonce, mac} (plain)     ------------> |  mac == HMAC(K, "site-vision/v1 edge-proof"
//!  |                                                  |         ‖ H(hello payload) ‖ host_nonce ‖ edge_nonce)
//!  | <------------ Welcome (tagged with k_h2e, #1)    |  or Refused{reason} (plain), logged
//! ```
//!
//! Session keys: `k_e2h = HMAC(K, "site-vision/v1 key e2h" ‖ H(hello) ‖ host_nonce ‖
//! edge_nonce)`, `k_h2e` likewise with `"... key h2e"`. The edge's proof shows the host the
//! edge holds K; a Welcome whose tag verifies under `k_h2e` (which depends on the edge's
//! fresh nonce) shows the edge the host holds K. Binding the Hello bytes means a
//! man-in-the-middle cannot alter the calibration or class list the host will trust.
//!
//! Every authenticated payload is `header ‖ body ‖ tag` with `tag = HMAC(k_dir, header ‖
//! body)[..16]`; the receiver checks the tag, then that the header's counter is strictly
//! above the last accepted one, so tampered, injected or replayed frames are rejected.

use std::collections::{BTreeMap, HashMap};

use hmac::{Hmac, Mac};
use rand::RngCore;
use sha2::{Digest, Sha256};

use crate::envelope::{kind_is_authenticated, EnvelopeError, Header, Message, MessageKind};
use crate::messages::DeviceId;

type HmacSha256 = Hmac<Sha256>;

/// Length of the truncated HMAC tag on every authenticated frame, bytes.
pub const TAG_LEN: usize = 16;

/// Length of a device key, bytes.
pub const KEY_LEN: usize = 32;

/// Length of a handshake nonce, bytes.
pub const NONCE_LEN: usize = 32;

const LABEL_PROOF: &[u8] = b"site-vision/v1 edge-proof";
const LABEL_E2H: &[u8] = b"site-vision/v1 key e2h";
const LABEL_H2E: &[u8] = b"site-vision/v1 key h2e";

/// Errors of key parsing and of opening authenticated frames.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum AuthError {
    /// A hex key string was not 64 hex digits.
    #[error("device key must be {expected} hex digits, got {len} characters{detail}")]
    BadKeyHex {
        /// Characters received.
        len: usize,
        /// Characters expected (64).
        expected: usize,
        /// Extra explanation (e.g. a non-hex character).
        detail: String,
    },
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

/// A 32-byte per-device key as provisioned in the site config. `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct DeviceKey([u8; KEY_LEN]);

impl std::fmt::Debug for DeviceKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("DeviceKey(<redacted>)")
    }
}

impl DeviceKey {
    /// Wraps raw key bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Parses 64 hex digits (either case).
    pub fn from_hex(text: &str) -> Result<Self, AuthError> {
        let text = text.trim();
        let bad = |detail: String| AuthError::BadKeyHex {
            len: text.chars().count(),
            expected: 2 * KEY_LEN,
            detail,
        };
        if text.len() != 2 * KEY_LEN || !text.is_ascii() {
            return Err(bad(String::new()));
        }
        let mut key = [0u8; KEY_LEN];
        for (i, pair) in text.as_bytes().chunks_exact(2).enumerate() {
            let digits = std::str::from_utf8(pair).map_err(|_| bad(String::new()))?;
            key[i] = u8::from_str_radix(digits, 16)
                .map_err(|_| bad(format!(" (not hex at position {}: {digits:?})", 2 * i)))?;
        }
        Ok(Self(key))
    }

    /// The raw key bytes.
    pub fn as_bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }
}

/// Where the host finds device keys (the site config). Implemented for maps and closures.
pub trait KeyStore {
    /// The key of `device`, `None` if the device is not provisioned.
    fn key_for(&self, device: DeviceId) -> Option<DeviceKey>;
}

impl KeyStore for HashMap<DeviceId, DeviceKey> {
    fn key_for(&self, device: DeviceId) -> Option<DeviceKey> {
        self.get(&device).cloned()
    }
}

impl KeyStore for BTreeMap<DeviceId, DeviceKey> {
    fn key_for(&self, device: DeviceId) -> Option<DeviceKey> {
        self.get(&device).cloned()
    }
}

impl<F: Fn(DeviceId) -> Option<DeviceKey>> KeyStore for F {
    fn key_for(&self, device: DeviceId) -> Option<DeviceKey> {
        self(device)
    }
}

/// A fresh random handshake nonce from the OS-seeded thread RNG.
pub fn random_nonce() -> [u8; NONCE_LEN] {
    let mut nonce = [0u8; NONCE_LEN];
    rand::rng().fill_bytes(&mut nonce);
    nonce
}

fn hmac(key: &[u8], parts: &[&[u8]]) -> HmacSha256 {
    // HMAC accepts keys of any length, so this cannot fail.
    let mut mac = <HmacSha256 as Mac>::new_from_slice(key).unwrap_or_else(|_| unreachable!());
    for part in parts {
        mac.update(part);
    }
    mac
}

/// The handshake transcript both sides compute: the Hello payload's hash and both nonces.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Transcript {
    hello_hash: [u8; 32],
    host_nonce: [u8; NONCE_LEN],
    edge_nonce: [u8; NONCE_LEN],
}

/// The two per-direction session keys derived from the device key and the transcript.
#[derive(Clone, PartialEq, Eq)]
pub struct SessionKeys {
    /// Key of the edge → host direction.
    pub edge_to_host: [u8; 32],
    /// Key of the host → edge direction.
    pub host_to_edge: [u8; 32],
}

impl std::fmt::Debug for SessionKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SessionKeys(<redacted>)")
    }
}

impl Transcript {
    /// The transcript of a handshake whose Hello frame payload was `hello_payload`.
    pub fn new(
        hello_payload: &[u8],
        host_nonce: [u8; NONCE_LEN],
        edge_nonce: [u8; NONCE_LEN],
    ) -> Self {
        Self {
            hello_hash: Sha256::digest(hello_payload).into(),
            host_nonce,
            edge_nonce,
        }
    }

    fn mac(&self, key: &DeviceKey, label: &[u8]) -> HmacSha256 {
        hmac(
            key.as_bytes(),
            &[label, &self.hello_hash, &self.host_nonce, &self.edge_nonce],
        )
    }

    /// The edge's proof of holding `key`.
    pub fn edge_proof(&self, key: &DeviceKey) -> [u8; 32] {
        self.mac(key, LABEL_PROOF).finalize().into_bytes().into()
    }

    /// Checks an edge proof in constant time.
    pub fn verify_edge_proof(&self, key: &DeviceKey, proof: &[u8; 32]) -> bool {
        self.mac(key, LABEL_PROOF).verify_slice(proof).is_ok()
    }

    /// The per-direction session keys.
    pub fn session_keys(&self, key: &DeviceKey) -> SessionKeys {
        SessionKeys {
            edge_to_host: self.mac(key, LABEL_E2H).finalize().into_bytes().into(),
            host_to_edge: self.mac(key, LABEL_H2E).finalize().into_bytes().into(),
        }
    }
}

/// The direction key's HMAC state after the key schedule, cloned for every frame (saves
/// two SHA-256 compressions per frame).
fn keyed(key: &[u8; 32]) -> HmacSha256 {
    hmac(key, &[])
}

fn tag(keyed: &HmacSha256, authenticated: &[u8]) -> [u8; TAG_LEN] {
    let mut mac = keyed.clone();
    mac.update(authenticated);
    let full = mac.finalize().into_bytes();
    let mut out = [0u8; TAG_LEN];
    out.copy_from_slice(&full[..TAG_LEN]);
    out
}

/// Seals outgoing messages of one direction: header with the next counter, body, tag.
#[derive(Clone)]
pub struct Sealer {
    mac: HmacSha256,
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
            mac: keyed(&key),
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
        message.encode_body(&mut payload)?;
        let t = tag(&self.mac, &payload);
        payload.extend_from_slice(&t);
        Ok(payload)
    }
}

/// Opens incoming authenticated payloads of one direction: checks tag, device and counter.
#[derive(Clone)]
pub struct Opener {
    mac: HmacSha256,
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
            mac: keyed(&key),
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
        let (authenticated, received_tag) = payload.split_at(payload.len() - TAG_LEN);
        let mut mac = self.mac.clone();
        mac.update(authenticated);
        let ok = mac.verify_truncated_left(received_tag).is_ok();
        if !ok {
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
        let body = &authenticated[header_len..];
        Ok((header, Message::decode_body(kind, body)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{Ack, Bye};

    fn pair() -> (Sealer, Opener) {
        let t = Transcript::new(b"hello bytes", [1; 32], [2; 32]);
        let keys = t.session_keys(&DeviceKey::from_bytes([9; 32]));
        (
            Sealer::new(keys.edge_to_host, 5),
            Opener::new(keys.edge_to_host, 5),
        )
    }

    fn ack(seq: u64) -> Message {
        Message::Ack(Ack {
            seq,
            host_time_us: 1000 + seq,
        })
    }

    #[test]
    fn sealed_frames_open_in_order() {
        let (mut s, mut o) = pair();
        for seq in 0..5 {
            let p = s.seal(&ack(seq)).unwrap();
            let (h, m) = o.open(&p).unwrap();
            assert_eq!(m, ack(seq));
            assert_eq!(h.counter, seq + 1);
        }
    }

    #[test]
    fn replay_and_tamper_are_rejected() {
        let (mut s, mut o) = pair();
        let first = s.seal(&ack(1)).unwrap();
        let second = s.seal(&ack(2)).unwrap();
        o.open(&first).unwrap();
        assert_eq!(
            o.open(&first),
            Err(AuthError::Replayed {
                counter: 1,
                last: 1
            })
        );
        let mut tampered = second.clone();
        let body_at = tampered.len() - TAG_LEN - 1;
        tampered[body_at] ^= 1;
        assert!(matches!(o.open(&tampered), Err(AuthError::BadTag { .. })));
        // The genuine frame still opens after the rejected ones.
        assert_eq!(o.open(&second).unwrap().1, ack(2));
    }

    #[test]
    fn other_key_or_direction_is_rejected() {
        let t = Transcript::new(b"hello bytes", [1; 32], [2; 32]);
        let keys = t.session_keys(&DeviceKey::from_bytes([9; 32]));
        let mut s = Sealer::new(keys.edge_to_host, 5);
        let mut reflected = Opener::new(keys.host_to_edge, 5);
        let p = s.seal(&Message::Bye(Bye { reason: "x".into() })).unwrap();
        assert!(matches!(reflected.open(&p), Err(AuthError::BadTag { .. })));
        let other = Transcript::new(b"hello bytes", [1; 32], [3; 32])
            .session_keys(&DeviceKey::from_bytes([9; 32]));
        assert_ne!(other.edge_to_host, keys.edge_to_host);
    }

    #[test]
    fn proof_depends_on_key_hello_and_nonces() {
        let key = DeviceKey::from_bytes([7; 32]);
        let t = Transcript::new(b"hello", [1; 32], [2; 32]);
        let proof = t.edge_proof(&key);
        assert!(t.verify_edge_proof(&key, &proof));
        assert!(!t.verify_edge_proof(&DeviceKey::from_bytes([8; 32]), &proof));
        assert!(!Transcript::new(b"hellO", [1; 32], [2; 32]).verify_edge_proof(&key, &proof));
        assert!(!Transcript::new(b"hello", [0; 32], [2; 32]).verify_edge_proof(&key, &proof));
    }

    #[test]
    fn key_hex_parses_and_rejects() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let key = DeviceKey::from_hex(hex).unwrap();
        assert_eq!(key.as_bytes()[1], 0x11);
        assert_eq!(key.as_bytes()[31], 0xff);
        assert!(matches!(
            DeviceKey::from_hex("abcd"),
            Err(AuthError::BadKeyHex { len: 4, .. })
        ));
        let bad = hex.replace('a', "g");
        assert!(matches!(
            DeviceKey::from_hex(&bad),
            Err(AuthError::BadKeyHex { .. })
        ));
        assert_eq!(format!("{key:?}"), "DeviceKey(<redacted>)");
        let sealer = Sealer::new([0xab; 32], 1);
        assert!(!format!("{sealer:?}").contains("171"), "{sealer:?}");
        assert_ne!(random_nonce(), random_nonce());
    }
}
