//! Per-box identities and the Noise handshake that opens every session.
//!
//! Each box holds one static X25519 secret and the host's public key; the host holds its own
//! secret and the site's registry of box public keys. The handshake is
//! `Noise_XK_25519_ChaChaPoly_SHA256` (the `snow` crate) with prologue [`PROLOGUE`]:
//!
//! ```text
//! box (initiator, knows the host's static key)               host (responder)
//!  | HandshakeInit   -> e, es                (48 B noise) --> |  nothing about the box yet
//!  | <-- HandshakeResponse   <- e, ee        (48 B noise)     |  proves the host's static key
//!  | HandshakeFinish -> s, se + Hello        (80 B + Hello) ->|  box's static key, encrypted;
//!  |                                                           |  looked up in the registry
//!  | <-- Welcome (or Denied), first transport frame (AEAD)    |
//! ```
//!
//! XK was chosen over IK because the responder only accepts a session after the initiator's
//! third message, which depends on the host's fresh ephemeral key: a recorded handshake
//! replayed later cannot complete, and the Hello (calibration, class list) travels with
//! forward secrecy. The box's static key is hidden from a passive observer, but not its
//! device id: every sealed frame's header (readable, authenticated) names the device, and
//! its counter and time show traffic volume and the box clock. Transport keys are the Noise
//! split; frames are sealed with explicit counters
//! (see [`crate::auth`]), so a frame lost on a serial line does not desynchronise the stream.

use snow::params::NoiseParams;
use snow::resolvers::{CryptoResolver, DefaultResolver};

/// The Noise protocol name of every session.
pub const NOISE_PATTERN: &str = "Noise_XK_25519_ChaChaPoly_SHA256";

/// Bound into every handshake hash: protocol name and version.
pub const PROLOGUE: &[u8] = b"site-vision/v3";

/// Length of a static key, bytes.
pub const KEY_LEN: usize = 32;

/// Largest Noise message this build writes or reads during the handshake, bytes.
pub const MAX_HANDSHAKE_LEN: usize = 4096;

/// Published example X25519 keys (RFC 7748 §6.1, Alice and Bob: the pairs every tutorial
/// pastes): refused at load as public keys, and their secrets refused as secrets.
pub const EXAMPLE_PUBLIC_KEYS: &[&str] = &[
    "8520f0098930a754748b7ddcb43ef75a0dbf3a0d26381af4eba4a98eaa9b4e6a",
    "de9edb7d7b7dc1b4d35b61c2ece435373f8343c85b78674dadfc7e146f882b4f",
];

/// The secrets of [`EXAMPLE_PUBLIC_KEYS`] (RFC 7748 §6.1).
pub const EXAMPLE_SECRET_KEYS: &[&str] = &[
    "77076d0a7318a57d3c16c17251b26645df4c2f87ebc0992ab177fba51db92c2a",
    "5dab087e624a8a4b79e17f8b83800ee66f3bb1292618b6fd1c2f8b27ff88e0eb",
];

/// Errors of keys and of the handshake.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum NoiseError {
    /// A hex key string was not 64 hex digits.
    #[error("a key must be 64 hex digits, got {len} characters{detail}")]
    BadKeyHex {
        /// Characters received.
        len: usize,
        /// Extra explanation (a non-hex character).
        detail: String,
    },
    /// A public key that gives no security: all zero, of low order, or an example from docs.
    #[error("unusable public key {fingerprint}: {why}")]
    WeakKey {
        /// The key's short fingerprint.
        fingerprint: String,
        /// Why it is refused.
        why: &'static str,
    },
    /// A handshake message did not decrypt or parse (tampered, wrong keys, wrong state).
    #[error("handshake message {stage} rejected: {detail}")]
    Handshake {
        /// Which message (`init`, `response`, `finish`).
        stage: &'static str,
        /// What the Noise state machine reported.
        detail: String,
    },
}

/// A static X25519 secret. `Debug` does not print it; dropped copies are overwritten.
#[derive(Clone, PartialEq, Eq)]
pub struct SecretKey([u8; KEY_LEN]);

impl Drop for SecretKey {
    fn drop(&mut self) {
        zeroize::Zeroize::zeroize(&mut self.0);
    }
}

impl std::fmt::Debug for SecretKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SecretKey(<redacted>, public {})", self.public())
    }
}

/// A static X25519 public key (a box's identity in the registry, or the host's).
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct PublicKey([u8; KEY_LEN]);

impl std::fmt::Debug for PublicKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PublicKey({})", self.fingerprint())
    }
}

impl std::fmt::Display for PublicKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.fingerprint())
    }
}

fn parse_hex(text: &str) -> Result<[u8; KEY_LEN], NoiseError> {
    let text = text.trim();
    let bad = |detail: String| NoiseError::BadKeyHex {
        len: text.chars().count(),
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
    Ok(key)
}

fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn dh() -> Box<dyn snow::types::Dh> {
    // The default resolver always provides Curve25519 with the `use-curve25519` feature.
    DefaultResolver
        .resolve_dh(&snow::params::DHChoice::Curve25519)
        .unwrap_or_else(|| unreachable!("snow built without curve25519"))
}

impl SecretKey {
    /// A fresh secret from the operating system's random source.
    pub fn generate() -> Self {
        let mut bytes = [0u8; KEY_LEN];
        rand::RngCore::fill_bytes(&mut rand::rng(), &mut bytes);
        Self(bytes)
    }

    /// Wraps raw secret bytes (deterministic identities in the simulator and tests).
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Parses 64 hex digits.
    pub fn from_hex(text: &str) -> Result<Self, NoiseError> {
        parse_hex(text).map(Self)
    }

    /// The 64 hex digits (for writing key files only).
    pub fn to_hex(&self) -> String {
        to_hex(&self.0)
    }

    /// The raw secret bytes.
    pub fn as_bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// Refuses secrets anyone could guess: all one byte (all zero included) or a published
    /// example ([`EXAMPLE_SECRET_KEYS`]). X25519 clamping makes every 32 bytes a valid key,
    /// so the public key alone cannot show this.
    pub fn check(&self) -> Result<(), NoiseError> {
        let weak = |why| NoiseError::WeakKey {
            fingerprint: self.public().fingerprint(),
            why,
        };
        if self.0.iter().all(|b| *b == self.0[0]) {
            return Err(weak("a secret of one repeated byte"));
        }
        if EXAMPLE_SECRET_KEYS.contains(&self.to_hex().as_str()) {
            return Err(weak("a published example secret"));
        }
        Ok(())
    }

    /// The matching public key (X25519 base-point multiplication).
    pub fn public(&self) -> PublicKey {
        let mut dh = dh();
        dh.set(&self.0);
        let mut out = [0u8; KEY_LEN];
        out.copy_from_slice(dh.pubkey());
        PublicKey(out)
    }
}

impl PublicKey {
    /// Wraps raw public key bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Parses 64 hex digits (does not judge the key: see [`PublicKey::check`]).
    pub fn from_hex(text: &str) -> Result<Self, NoiseError> {
        parse_hex(text).map(Self)
    }

    /// The 64 hex digits.
    pub fn to_hex(&self) -> String {
        to_hex(&self.0)
    }

    /// The raw key bytes.
    pub fn as_bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// A short fingerprint for logs and listings: the first 8 bytes of SHA-256, in hex.
    pub fn fingerprint(&self) -> String {
        use sha2::Digest;
        let digest = sha2::Sha256::digest(self.0);
        format!("sha256:{}", to_hex(&digest[..8]))
    }

    /// Refuses keys that give no security: all zero, of small order (every shared secret
    /// with them is zero), or one of the [`EXAMPLE_PUBLIC_KEYS`].
    pub fn check(&self) -> Result<(), NoiseError> {
        let weak = |why| NoiseError::WeakKey {
            fingerprint: self.fingerprint(),
            why,
        };
        if self.0 == [0u8; KEY_LEN] {
            return Err(weak("all zero"));
        }
        if EXAMPLE_PUBLIC_KEYS.contains(&self.to_hex().as_str()) {
            return Err(weak("an example key from the documentation"));
        }
        let mut dh = dh();
        dh.set(SecretKey::generate().as_bytes());
        let mut shared = [0u8; KEY_LEN];
        if dh.dh(&self.0, &mut shared).is_err() || shared == [0u8; KEY_LEN] {
            return Err(weak("of small order (every shared secret with it is zero)"));
        }
        Ok(())
    }
}

/// The two per-direction transport keys of a completed handshake (the Noise split).
#[derive(Clone, PartialEq, Eq)]
pub struct TransportKeys {
    /// Key of the box → host direction.
    pub edge_to_host: [u8; KEY_LEN],
    /// Key of the host → box direction.
    pub host_to_edge: [u8; KEY_LEN],
}

impl std::fmt::Debug for TransportKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TransportKeys(<redacted>)")
    }
}

fn params() -> NoiseParams {
    // A constant, valid name: parsing cannot fail.
    NOISE_PATTERN
        .parse()
        .unwrap_or_else(|_| unreachable!("bad noise pattern"))
}

fn noise_err(stage: &'static str) -> impl Fn(snow::Error) -> NoiseError {
    move |e| NoiseError::Handshake {
        stage,
        detail: e.to_string(),
    }
}

fn split(hs: &mut snow::HandshakeState) -> TransportKeys {
    let (initiator_to_responder, responder_to_initiator) = hs.dangerously_get_raw_split();
    TransportKeys {
        edge_to_host: initiator_to_responder,
        host_to_edge: responder_to_initiator,
    }
}

/// The box's side of a handshake in progress (after [`Initiator::start`]).
pub struct Initiator {
    hs: snow::HandshakeState,
}

impl std::fmt::Debug for Initiator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Initiator")
    }
}

impl Initiator {
    /// Starts a handshake towards the host whose static key is `host`; returns the state and
    /// the first Noise message (for a `HandshakeInit`).
    pub fn start(secret: &SecretKey, host: &PublicKey) -> Result<(Self, Vec<u8>), NoiseError> {
        let err = noise_err("init");
        let mut hs = snow::Builder::new(params())
            .local_private_key(secret.as_bytes())
            .and_then(|b| b.remote_public_key(host.as_bytes()))
            .and_then(|b| b.prologue(PROLOGUE))
            .and_then(|b| b.build_initiator())
            .map_err(&err)?;
        let mut out = vec![0u8; MAX_HANDSHAKE_LEN];
        let n = hs.write_message(&[], &mut out).map_err(&err)?;
        out.truncate(n);
        Ok((Self { hs }, out))
    }

    /// Reads the host's `HandshakeResponse`. A message that does not verify (injected,
    /// tampered) leaves the state as it was, so the genuine response can still be read.
    pub fn read_response(&mut self, response: &[u8]) -> Result<(), NoiseError> {
        if response.len() > MAX_HANDSHAKE_LEN {
            return Err(NoiseError::Handshake {
                stage: "response",
                detail: "message too long".into(),
            });
        }
        let mut scratch = vec![0u8; MAX_HANDSHAKE_LEN];
        self.hs
            .read_message(response, &mut scratch)
            .map_err(noise_err("response"))?;
        Ok(())
    }

    /// After [`Initiator::read_response`]: writes the last message, which carries `hello`
    /// (the Hello body) encrypted; returns it and the transport keys.
    pub fn finish(mut self, hello: &[u8]) -> Result<(Vec<u8>, TransportKeys), NoiseError> {
        if hello.len() + 128 > MAX_HANDSHAKE_LEN {
            return Err(NoiseError::Handshake {
                stage: "finish",
                detail: "Hello too long".into(),
            });
        }
        let mut out = vec![0u8; MAX_HANDSHAKE_LEN];
        let n = self
            .hs
            .write_message(hello, &mut out)
            .map_err(noise_err("finish"))?;
        out.truncate(n);
        Ok((out, split(&mut self.hs)))
    }
}

/// The host's side of a handshake in progress (after [`Responder::start`]).
pub struct Responder {
    hs: snow::HandshakeState,
}

impl std::fmt::Debug for Responder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Responder")
    }
}

/// What the host learns from a completed handshake.
#[derive(Debug)]
pub struct Completed {
    /// The box's static public key (look it up in the registry).
    pub remote: PublicKey,
    /// The Hello body the box sent, decrypted (not yet decoded).
    pub hello: Vec<u8>,
    /// The transport keys.
    pub keys: TransportKeys,
}

impl Responder {
    /// Reads a box's `HandshakeInit` with the host's `secret`; returns the state and the
    /// response message. Costs two X25519 operations: rate-limit callers per source.
    pub fn start(secret: &SecretKey, init: &[u8]) -> Result<(Self, Vec<u8>), NoiseError> {
        let err = noise_err("init");
        if init.len() > MAX_HANDSHAKE_LEN {
            return Err(NoiseError::Handshake {
                stage: "init",
                detail: "message too long".into(),
            });
        }
        let mut hs = snow::Builder::new(params())
            .local_private_key(secret.as_bytes())
            .and_then(|b| b.prologue(PROLOGUE))
            .and_then(|b| b.build_responder())
            .map_err(&err)?;
        let mut scratch = vec![0u8; MAX_HANDSHAKE_LEN];
        hs.read_message(init, &mut scratch).map_err(&err)?;
        let mut out = vec![0u8; MAX_HANDSHAKE_LEN];
        let n = hs
            .write_message(&[], &mut out)
            .map_err(noise_err("response"))?;
        out.truncate(n);
        Ok((Self { hs }, out))
    }

    /// Reads the box's `HandshakeFinish`: its static key and its Hello. A message that does
    /// not verify leaves the state as it was (the genuine one can still come).
    pub fn finish(&mut self, finish: &[u8]) -> Result<Completed, NoiseError> {
        let err = noise_err("finish");
        if finish.len() > MAX_HANDSHAKE_LEN {
            return Err(NoiseError::Handshake {
                stage: "finish",
                detail: "message too long".into(),
            });
        }
        let mut hello = vec![0u8; MAX_HANDSHAKE_LEN];
        let n = self.hs.read_message(finish, &mut hello).map_err(&err)?;
        hello.truncate(n);
        let remote = self
            .hs
            .get_remote_static()
            .and_then(|k| <[u8; KEY_LEN]>::try_from(k).ok())
            .map(PublicKey)
            .ok_or_else(|| NoiseError::Handshake {
                stage: "finish",
                detail: "no static key".into(),
            })?;
        Ok(Completed {
            remote,
            hello,
            keys: split(&mut self.hs),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair() -> (SecretKey, SecretKey) {
        (
            SecretKey::from_bytes([3; 32]),
            SecretKey::from_bytes([4; 32]),
        )
    }

    #[test]
    fn handshake_agrees_on_keys_and_identity() {
        let (boxk, host) = pair();
        let (mut init, m1) = Initiator::start(&boxk, &host.public()).unwrap();
        assert_eq!(m1.len(), 48, "e + empty payload tag");
        let (mut resp, m2) = Responder::start(&host, &m1).unwrap();
        assert_eq!(m2.len(), 48);
        // An injected response first: rejected, and the genuine one still works.
        let mut forged = m2.clone();
        forged[40] ^= 1;
        assert!(init.read_response(&forged).is_err());
        init.read_response(&m2).unwrap();
        let (m3, edge_keys) = init.finish(b"hello body").unwrap();
        assert_eq!(m3.len(), 48 + 10 + 16);
        let mut forged = m3.clone();
        forged[50] ^= 1;
        assert!(resp.finish(&forged).is_err());
        let done = resp.finish(&m3).unwrap();
        assert_eq!(done.remote, boxk.public());
        assert_eq!(done.hello, b"hello body");
        assert_eq!(done.keys, edge_keys);
        assert_ne!(done.keys.edge_to_host, done.keys.host_to_edge);
    }

    #[test]
    fn a_box_without_the_host_secret_cannot_answer() {
        let (boxk, host) = pair();
        let impostor = SecretKey::from_bytes([5; 32]);
        let (_init, m1) = Initiator::start(&boxk, &host.public()).unwrap();
        assert!(Responder::start(&impostor, &m1).is_err());
    }

    #[test]
    fn a_replayed_finish_does_not_complete_a_new_handshake() {
        let (boxk, host) = pair();
        let (mut init, m1) = Initiator::start(&boxk, &host.public()).unwrap();
        let (mut resp, m2) = Responder::start(&host, &m1).unwrap();
        init.read_response(&m2).unwrap();
        let (m3, _) = init.finish(b"x").unwrap();
        resp.finish(&m3).unwrap();
        // The same first message again: the host answers with a fresh ephemeral key, so
        // the recorded third message no longer decrypts.
        let (mut resp2, _m2b) = Responder::start(&host, &m1).unwrap();
        assert!(resp2.finish(&m3).is_err());
    }

    #[test]
    fn keys_parse_print_and_weak_keys_are_refused() {
        let s = SecretKey::from_bytes([7; 32]);
        let p = s.public();
        assert_eq!(PublicKey::from_hex(&p.to_hex()).unwrap(), p);
        assert_eq!(SecretKey::from_hex(&s.to_hex()).unwrap(), s);
        assert!(!format!("{s:?}").contains(&s.to_hex()));
        p.check().unwrap();
        // The RFC 7748 example pairs are what the constants say they are.
        for (sk, pk) in EXAMPLE_SECRET_KEYS.iter().zip(EXAMPLE_PUBLIC_KEYS) {
            let secret = SecretKey::from_hex(sk).unwrap();
            assert_eq!(secret.public().to_hex(), *pk);
            assert!(secret.check().is_err());
        }
        assert!(SecretKey::from_bytes([0; 32]).check().is_err());
        assert!(s.check().is_err(), "one repeated byte");
        let mut fine = [7u8; 32];
        fine[9] = 8;
        SecretKey::from_bytes(fine).check().unwrap();
        assert!(PublicKey::from_bytes([0; 32]).check().is_err());
        let mut one = [0u8; 32];
        one[0] = 1; // the point of order 4 with u = 1
        assert!(PublicKey::from_bytes(one).check().is_err());
        for ex in EXAMPLE_PUBLIC_KEYS {
            assert!(PublicKey::from_hex(ex).unwrap().check().is_err());
        }
        assert!(matches!(
            PublicKey::from_hex("abc"),
            Err(NoiseError::BadKeyHex { len: 3, .. })
        ));
        assert_ne!(SecretKey::generate(), SecretKey::generate());
    }
}
