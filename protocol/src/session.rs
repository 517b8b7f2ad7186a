//! Encrypted sessions over a [`Link`]: the Noise handshake of [`crate::noise`] with
//! timeouts, then [`SessionTx::send`] / [`SessionRx::recv`] that do envelope, AEAD, counters
//! and framing ([`crate::auth`]). The halves are independent (send acks from one task while
//! another receives).
//!
//! Nothing unsealed changes an established session: plain frames are counted and dropped,
//! except handshake messages on the host side, which [`SessionRx::recv`] hands back as
//! [`SessionError::Handshake`] so that [`Renewal`] runs a new handshake beside the session
//! (a box restarting on a serial line); the old session is replaced only when the new one
//! completes.
//!
//! ```no_run
//! # async fn demo(keys: protocol::session::BoxKeys, hello: protocol::Hello, clock: protocol::time::SharedClock)
//! # -> Result<(), protocol::session::SessionError> {
//! use protocol::{link::Link, session::edge_handshake, Message};
//! let link = Link::connect_tcp("127.0.0.1:7700").await?;
//! let session = edge_handshake(link, &keys, &hello, &clock).await?;
//! let resend_after = session.last_acked_seq; // resend buffered reports with seq > this
//! let (mut tx, mut rx) = (session.tx, session.rx);
//! tx.send(&Message::Bye(protocol::Bye { reason: "done".into() })).await?;
//! let _reply = rx.recv().await?;
//! # Ok(()) }
//! ```
//!
//! Errors from [`SessionRx::recv`] that only reject one frame (see
//! [`SessionError::is_frame_rejection`]) leave the session usable: log, count, call `recv`
//! again. Everything else means the link is gone; reconnect and handshake again.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::auth::{AuthError, Opener, Sealer};
use crate::envelope::{decode_plain, encode_plain, EnvelopeError, Header, Message, MessageKind};
use crate::framing::{encode_frame, DecoderStats, FrameDecoder, FrameError};
use crate::link::{Link, LinkError, LinkRx, LinkTx};
use crate::messages::{Denied, DeviceId, Hello, NoiseMessage, Welcome};
use crate::noise::{
    Completed, Initiator, NoiseError, PublicKey, Responder, SecretKey, TransportKeys,
};

/// Receives each new session's Hello and transport keys on the box side: the simulator's key
/// log (like TLS's SSLKEYLOGFILE) so its wire tap can read sealed frames and record the Hello
/// that travels encrypted. Never set on a real box (no CLI or config path sets it).
#[derive(Clone)]
pub struct KeyLog(pub Arc<KeyLogFn>);

/// The callback inside a [`KeyLog`].
pub type KeyLogFn = dyn Fn(&Hello, &TransportKeys) + Send + Sync;

impl std::fmt::Debug for KeyLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("KeyLog")
    }
}
use crate::time::SharedClock;

/// Default limit for a whole handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// Handshake inits one `host_handshake` answers before it gives up.
const MAX_INITS: u32 = 16;

/// Handshakes kept pending at once (the newest): an injected init does not push out the
/// genuine one, whose finish is tried against each.
const MAX_PENDING: usize = 4;

/// Tries `finish` against every pending responder; the one it completes is removed.
fn finish_any(
    pending: &mut VecDeque<Responder>,
    finish: &[u8],
) -> Option<Result<Completed, NoiseError>> {
    let mut last = None;
    for i in 0..pending.len() {
        match pending[i].finish(finish) {
            Ok(done) => {
                pending.remove(i);
                return Some(Ok(done));
            }
            Err(e) => last = Some(Err(e)),
        }
    }
    last
}

fn push_pending(pending: &mut VecDeque<Responder>, responder: Responder) {
    if pending.len() == MAX_PENDING {
        pending.pop_front();
    }
    pending.push_back(responder);
}

/// Bytes read from the link per call.
const READ_CHUNK: usize = 2048;

/// Errors of sessions and handshakes.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The link failed or closed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The handshake did not finish in time.
    #[error("handshake with {peer} timed out after {timeout:?}")]
    Timeout {
        /// Peer description.
        peer: String,
        /// The limit.
        timeout: Duration,
    },
    /// The host denied this box (sealed: the key is not enrolled for the device, or was
    /// revoked).
    #[error("host denied the session: {reason}")]
    Denied {
        /// The host's reason.
        reason: String,
    },
    /// Host side: the handshake completed with a key the registry does not accept for the
    /// device the Hello claims (unknown key, another box's id, revoked). The box got one
    /// generic `Denied`.
    #[error("box key {key} is not enrolled for device {claimed} (or was revoked)")]
    NotEnrolled {
        /// The device id the Hello claimed.
        claimed: DeviceId,
        /// Fingerprint of the key the box proved.
        key: String,
    },
    /// A Noise message did not verify.
    #[error(transparent)]
    Noise(#[from] NoiseError),
    /// A handshake message arrived out of order.
    #[error("expected {expected} during the handshake, got kind {got}")]
    Unexpected {
        /// What the state machine waited for.
        expected: &'static str,
        /// The kind byte received.
        got: u8,
    },
    /// A handshake frame did not decode.
    #[error("malformed handshake frame: {0}")]
    Envelope(#[from] EnvelopeError),
    /// A received frame was rejected (tampered, injected, replayed, unknown kind, bad body);
    /// the session continues.
    #[error("frame rejected: {0}")]
    Rejected(#[from] AuthError),
    /// An outgoing message is too large to frame.
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// Host side: a handshake frame arrived inside the session (a box restarting on a line
    /// that stayed up, or an injection). Not fatal: hand it to [`Renewal::feed`].
    #[error("handshake frame of kind {kind} inside the session")]
    Handshake {
        /// The frame's kind byte.
        kind: u8,
        /// The frame payload.
        payload: Vec<u8>,
    },
}

impl SessionError {
    /// True if only one received frame was rejected and the session is still usable.
    pub fn is_frame_rejection(&self) -> bool {
        matches!(self, Self::Rejected(_))
    }
}

/// Live counters of one session's receive side (shared, readable from any task).
#[derive(Debug, Default)]
pub struct SessionCounters {
    /// Bytes received from the link.
    pub bytes_in: AtomicU64,
    /// Frames that passed COBS + CRC.
    pub frames_ok: AtomicU64,
    /// Bytes the frame decoder dropped (garbage, broken and oversize frames).
    pub bytes_dropped: AtomicU64,
    /// Frames failing the CRC.
    pub crc_errors: AtomicU64,
    /// Frames failing COBS.
    pub cobs_errors: AtomicU64,
    /// Frames over the size limit.
    pub oversize_frames: AtomicU64,
    /// Frames with a bad tag (tampered or injected).
    pub bad_tags: AtomicU64,
    /// Frames with a stale counter (replayed).
    pub replayed: AtomicU64,
    /// Authentic frames of a kind unknown to this build (skipped).
    pub unknown_kinds: AtomicU64,
    /// Other rejected frames (bad envelope or body, wrong device, plain kind in session).
    pub other_rejected: AtomicU64,
    /// Messages delivered by `recv`.
    pub messages_in: AtomicU64,
    /// Messages sent (counted on the sending half).
    pub messages_out: AtomicU64,
    /// Bytes sent on the wire (counted on the sending half).
    pub bytes_out: AtomicU64,
}

/// A plain snapshot of [`SessionCounters`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SessionStats {
    /// Frame decoder counters.
    pub decoder: DecoderStats,
    /// Frames with a bad tag.
    pub bad_tags: u64,
    /// Replayed frames.
    pub replayed: u64,
    /// Skipped unknown kinds.
    pub unknown_kinds: u64,
    /// Other rejected frames.
    pub other_rejected: u64,
    /// Messages delivered.
    pub messages_in: u64,
    /// Messages sent.
    pub messages_out: u64,
    /// Bytes sent.
    pub bytes_out: u64,
}

impl SessionCounters {
    /// A consistent-enough snapshot for health reports.
    pub fn snapshot(&self) -> SessionStats {
        let r = |a: &AtomicU64| a.load(Ordering::Relaxed);
        SessionStats {
            decoder: DecoderStats {
                bytes_in: r(&self.bytes_in),
                frames_ok: r(&self.frames_ok),
                bytes_dropped: r(&self.bytes_dropped),
                crc_errors: r(&self.crc_errors),
                cobs_errors: r(&self.cobs_errors),
                oversize_frames: r(&self.oversize_frames),
            },
            bad_tags: r(&self.bad_tags),
            replayed: r(&self.replayed),
            unknown_kinds: r(&self.unknown_kinds),
            other_rejected: r(&self.other_rejected),
            messages_in: r(&self.messages_in),
            messages_out: r(&self.messages_out),
            bytes_out: r(&self.bytes_out),
        }
    }

    fn store_decoder(&self, s: DecoderStats) {
        self.bytes_in.store(s.bytes_in, Ordering::Relaxed);
        self.frames_ok.store(s.frames_ok, Ordering::Relaxed);
        self.bytes_dropped.store(s.bytes_dropped, Ordering::Relaxed);
        self.crc_errors.store(s.crc_errors, Ordering::Relaxed);
        self.cobs_errors.store(s.cobs_errors, Ordering::Relaxed);
        self.oversize_frames
            .store(s.oversize_frames, Ordering::Relaxed);
    }

    fn count_rejection(&self, e: &AuthError) {
        let counter = match e {
            AuthError::BadTag { .. } => &self.bad_tags,
            AuthError::Replayed { .. } => &self.replayed,
            AuthError::Envelope(EnvelopeError::UnknownKind { .. }) => &self.unknown_kinds,
            _ => &self.other_rejected,
        };
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

/// Receives raw payloads from a link: the frame decoder plus a small queue of payloads that
/// arrived in the same chunk.
struct FrameReader {
    link: LinkRx,
    decoder: FrameDecoder,
    /// Payloads of the last read, each with the wire bytes that followed it in that read.
    queue: VecDeque<(Vec<u8>, usize)>,
    buf: Box<[u8]>,
    counters: Arc<SessionCounters>,
    /// Wire bytes from the first byte of the frame [`FrameReader::next_payload`] returned
    /// last to the end of the read it came in (its own and those that followed it).
    last_frame_span: usize,
}

impl FrameReader {
    fn new(link: LinkRx, counters: Arc<SessionCounters>) -> Self {
        Self {
            link,
            decoder: FrameDecoder::new(),
            queue: VecDeque::new(),
            buf: vec![0u8; READ_CHUNK].into_boxed_slice(),
            counters,
            last_frame_span: 0,
        }
    }

    /// The next CRC-valid payload. Cancel-safe.
    async fn next_payload(&mut self) -> Result<Vec<u8>, LinkError> {
        loop {
            if let Some((p, after)) = self.queue.pop_front() {
                self.last_frame_span = crate::framing::frame_len_upper_bound(p.len()) + after;
                return Ok(p);
            }
            let n = self.link.recv(&mut self.buf).await?;
            let queue = &mut self.queue;
            self.decoder
                .push(&self.buf[..n], |p| queue.push_back((p.to_vec(), 0)));
            // A read that holds several frames (a Health and the Delivery sent behind it)
            // ends with the last one: each frame is followed by the later ones and by the
            // start of a frame still incomplete.
            let mut after = self.decoder.buffered_len();
            for (p, a) in self.queue.iter_mut().rev() {
                *a = after;
                after += crate::framing::frame_len_upper_bound(p.len());
            }
            self.counters.store_decoder(self.decoder.stats());
        }
    }
}

/// Sending half of an authenticated session.
pub struct SessionTx {
    link: LinkTx,
    sealer: Sealer,
    device: DeviceId,
    counters: Arc<SessionCounters>,
}

impl std::fmt::Debug for SessionTx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SessionTx(device {}, {})", self.device, self.link.peer())
    }
}

impl SessionTx {
    /// Seals, frames and sends one message (not cancel-safe: a dropped future may have
    /// sent part of a frame, which the receiver then drops as a broken frame).
    pub async fn send(&mut self, message: &Message) -> Result<(), SessionError> {
        let payload = self.sealer.seal(message)?;
        self.send_sealed(&payload).await
    }

    /// Sends `Bye` and shuts the link's sending direction.
    pub async fn close(mut self, reason: &str) -> Result<(), SessionError> {
        let result = self
            .send(&Message::Bye(crate::messages::Bye {
                reason: reason.into(),
            }))
            .await;
        self.link.shutdown().await;
        result
    }

    /// The device this session belongs to.
    pub fn device(&self) -> DeviceId {
        self.device
    }

    /// The session's shared counters.
    pub fn counters(&self) -> Arc<SessionCounters> {
        self.counters.clone()
    }

    /// Frames and sends an already sealed payload.
    async fn send_sealed(&mut self, payload: &[u8]) -> Result<(), SessionError> {
        let mut wire = Vec::with_capacity(payload.len() + payload.len() / 254 + 8);
        encode_frame(payload, &mut wire)?;
        self.link.send(&wire).await?;
        self.counters.messages_out.fetch_add(1, Ordering::Relaxed);
        self.counters
            .bytes_out
            .fetch_add(wire.len() as u64, Ordering::Relaxed);
        Ok(())
    }

    /// Sends raw bytes, bypassing sealing and framing (tests and fault injection only).
    #[doc(hidden)]
    pub async fn send_raw(&mut self, bytes: &[u8]) -> Result<(), SessionError> {
        Ok(self.link.send(bytes).await?)
    }
}

/// Receiving half of an authenticated session.
pub struct SessionRx {
    reader: FrameReader,
    opener: Opener,
    device: DeviceId,
    /// Host side: hand handshake frames back (for [`Renewal`]) instead of dropping them.
    accepts_handshakes: bool,
}

impl std::fmt::Debug for SessionRx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "SessionRx(device {}, {})",
            self.device,
            self.reader.link.peer()
        )
    }
}

impl SessionRx {
    /// The next authentic message. Frame-level rejections come back as
    /// [`SessionError::Rejected`] (already counted); the session continues after them.
    /// Cancel-safe (usable in `select!`).
    pub async fn recv(&mut self) -> Result<Message, SessionError> {
        self.recv_with_header().await.map(|(_, m)| m)
    }

    /// Like [`SessionRx::recv`], with the envelope header (counter, header time).
    pub async fn recv_with_header(&mut self) -> Result<(Header, Message), SessionError> {
        let payload = self.reader.next_payload().await?;
        match self.opener.open(&payload) {
            Ok(v) => {
                self.reader
                    .counters
                    .messages_in
                    .fetch_add(1, Ordering::Relaxed);
                Ok(v)
            }
            Err(AuthError::NotAuthenticated { kind })
                if self.accepts_handshakes
                    && (kind == MessageKind::HandshakeInit as u8
                        || kind == MessageKind::HandshakeFinish as u8) =>
            {
                Err(SessionError::Handshake { kind, payload })
            }
            Err(e) => {
                self.reader.counters.count_rejection(&e);
                tracing::debug!(device = self.device, error = %e, "frame rejected");
                Err(SessionError::Rejected(e))
            }
        }
    }

    /// When the first byte of the last received frame arrived, for a read that ended at
    /// `end_us`: on a serial line a frame takes its length × the byte time
    /// ([`LinkRx::byte_time_ns`]), and the frames that followed it in the same read theirs,
    /// so a timestamp taken as the read completes is late by all of that. It holds where the
    /// configured baud is the line's rate and nothing queued ahead of the frame; a USB
    /// modem's fictitious baud or an adapter's latency timer is not corrected.
    /// NTP-style exchanges date both directions by their frames' first bytes: their frames
    /// differ in length (a Health is several times an Ack), and dated at their ends, half the
    /// difference of their durations became clock offset (hil-sim's box on a 115 200-baud
    /// line: 3.5–6.2 ms behind in five runs; 2.7 ms behind to 0.4 ms ahead in three after).
    pub fn frame_start_us(&self, end_us: u64) -> u64 {
        let ns = self.reader.last_frame_span as u64 * self.reader.link.byte_time_ns();
        end_us.saturating_sub(ns / 1000)
    }

    /// The device this session belongs to.
    pub fn device(&self) -> DeviceId {
        self.device
    }

    /// The session's shared counters (decoder + authentication), for health and metrics.
    pub fn counters(&self) -> Arc<SessionCounters> {
        self.reader.counters.clone()
    }

    /// Snapshot of the counters.
    pub fn stats(&self) -> SessionStats {
        self.reader.counters.snapshot()
    }
}

/// What a box holds: its own static secret and the host's public key. Nothing in it lets the
/// box pass for another box or for the host.
#[derive(Debug, Clone)]
pub struct BoxKeys {
    /// This box's static secret (its key file).
    pub secret: SecretKey,
    /// The host's static public key.
    pub host: PublicKey,
}

/// The host's view of enrolled box keys, asked at every handshake and again during a
/// session (revocation, the end of a rotation's grace period).
pub trait Registry: Send + Sync {
    /// The device `key` is enrolled for and accepted now; `None` if unknown, revoked or past
    /// its grace period.
    fn device_for(&self, key: &PublicKey) -> Option<DeviceId>;
}

impl Registry for std::collections::HashMap<PublicKey, DeviceId> {
    fn device_for(&self, key: &PublicKey) -> Option<DeviceId> {
        self.get(key).copied()
    }
}

impl Registry for std::collections::BTreeMap<PublicKey, DeviceId> {
    fn device_for(&self, key: &PublicKey) -> Option<DeviceId> {
        self.get(key).copied()
    }
}

/// What the host holds: its static secret and the registry of box keys.
#[derive(Clone)]
pub struct HostKeys {
    /// The host's static secret (its key file).
    pub secret: SecretKey,
    /// Enrolled box keys.
    pub registry: Arc<dyn Registry>,
}

impl std::fmt::Debug for HostKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "HostKeys(host {})", self.secret.public())
    }
}

/// The one reason every refusal gives (nothing about whether a device id exists).
pub const DENIED_REASON: &str =
    "this box's key is not enrolled for the device it claims, or was revoked";

/// An established session on the box side.
#[derive(Debug)]
pub struct EdgeSession {
    /// Sending half (reports, health, bye).
    pub tx: SessionTx,
    /// Receiving half (acks, config, bye).
    pub rx: SessionRx,
    /// From Welcome: the host has every report up to and including this seq.
    pub last_acked_seq: Option<u64>,
    /// From Welcome: host clock at send, UTC µs.
    pub host_time_us: u64,
    /// Box clock when Welcome's first byte arrived, UTC µs (with `host_time_us`: a first
    /// clock offset).
    pub welcome_received_us: u64,
}

/// An established session on the host side.
#[derive(Debug)]
pub struct HostSession {
    /// Sending half (acks, config, bye).
    pub tx: SessionTx,
    /// Receiving half (reports, health, bye).
    pub rx: SessionRx,
    /// The authenticated device.
    pub device: DeviceId,
    /// The static key the box proved (check it against the registry during the session).
    pub box_key: PublicKey,
}

async fn send_plain(link: &mut LinkTx, message: &Message) -> Result<(), SessionError> {
    // Handshake frames name no device: the box's identity is only in the encrypted Hello.
    let payload = encode_plain(message, 0, 0)?;
    let mut wire = Vec::new();
    encode_frame(&payload, &mut wire)?;
    link.send(&wire).await?;
    Ok(())
}

/// The body of the plain handshake frame `payload` if it is of `kind`; `None` (logged) for
/// anything else: stale frames of a previous session, injections, a protocol-2 peer.
fn handshake_body(payload: &[u8], kind: MessageKind) -> Option<Vec<u8>> {
    match decode_plain(payload) {
        Ok((_, Message::HandshakeInit(m))) if kind == MessageKind::HandshakeInit => Some(m.noise),
        Ok((_, Message::HandshakeResponse(m))) if kind == MessageKind::HandshakeResponse => {
            Some(m.noise)
        }
        Ok((_, Message::HandshakeFinish(m))) if kind == MessageKind::HandshakeFinish => {
            Some(m.noise)
        }
        Ok((h, _)) => {
            tracing::debug!(kind = h.kind, want = ?kind, "skipping a frame during the handshake");
            None
        }
        Err(EnvelopeError::UnsupportedVersion { version, .. }) => {
            tracing::warn!(
                version,
                "a peer speaking protocol {version} (shared-key handshake) tried to connect: \
                 update it to protocol 3 and enrol its key"
            );
            None
        }
        Err(e) => {
            tracing::debug!(error = %e, "dropping an undecodable frame during the handshake");
            None
        }
    }
}

/// Box side: Noise XK towards the host's key, the Hello inside the last message, then the
/// host's sealed Welcome (or Denied). Unsealed frames, forged responses and anything that
/// does not verify are skipped, never fatal: only the time limit ends a handshake that the
/// host does not complete. Gives up after [`HANDSHAKE_TIMEOUT`].
pub async fn edge_handshake(
    link: Link,
    keys: &BoxKeys,
    hello: &Hello,
    clock: &SharedClock,
) -> Result<EdgeSession, SessionError> {
    edge_handshake_with_timeout(link, keys, hello, clock, HANDSHAKE_TIMEOUT).await
}

/// [`edge_handshake`] with an explicit time limit.
pub async fn edge_handshake_with_timeout(
    link: Link,
    keys: &BoxKeys,
    hello: &Hello,
    clock: &SharedClock,
    timeout: Duration,
) -> Result<EdgeSession, SessionError> {
    edge_handshake_logged(link, keys, hello, clock, timeout, None).await
}

/// [`edge_handshake_with_timeout`] that hands the session's keys to `key_log`.
pub async fn edge_handshake_logged(
    link: Link,
    keys: &BoxKeys,
    hello: &Hello,
    clock: &SharedClock,
    timeout: Duration,
    key_log: Option<&KeyLog>,
) -> Result<EdgeSession, SessionError> {
    let peer = link.peer().to_string();
    tokio::time::timeout(
        timeout,
        edge_handshake_inner(link, keys, hello, clock, key_log),
    )
    .await
    .unwrap_or(Err(SessionError::Timeout { peer, timeout }))
}

async fn edge_handshake_inner(
    link: Link,
    keys: &BoxKeys,
    hello: &Hello,
    clock: &SharedClock,
    key_log: Option<&KeyLog>,
) -> Result<EdgeSession, SessionError> {
    let device = hello.device;
    let (mut tx, rx) = link.split();
    let counters = Arc::new(SessionCounters::default());
    let mut reader = FrameReader::new(rx, counters.clone());
    let (mut initiator, init) = Initiator::start(&keys.secret, &keys.host)?;
    send_plain(
        &mut tx,
        &Message::HandshakeInit(NoiseMessage { noise: init }),
    )
    .await?;
    loop {
        let payload = reader.next_payload().await?;
        let Some(response) = handshake_body(&payload, MessageKind::HandshakeResponse) else {
            counters.other_rejected.fetch_add(1, Ordering::Relaxed);
            continue;
        };
        match initiator.read_response(&response) {
            Ok(()) => break,
            Err(e) => {
                counters.bad_tags.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(device, error = %e, "a handshake response that does not verify (not our host, or forged): skipped");
            }
        }
    }
    let mut hello_body = Vec::with_capacity(256);
    Message::Hello(hello.clone()).encode_body(&mut hello_body)?;
    let (finish, session_keys) = initiator.finish(&hello_body)?;
    if let Some(log) = key_log {
        (log.0)(hello, &session_keys);
    }
    send_plain(
        &mut tx,
        &Message::HandshakeFinish(NoiseMessage { noise: finish }),
    )
    .await?;
    let mut opener = Opener::new(session_keys.host_to_edge, device);
    let welcome = loop {
        let payload = reader.next_payload().await?;
        match opener.open(&payload) {
            Ok((_, Message::Welcome(w))) => break w,
            Ok((_, Message::Denied(d))) => return Err(SessionError::Denied { reason: d.reason }),
            Ok((h, _)) => {
                return Err(SessionError::Unexpected {
                    expected: "Welcome",
                    got: h.kind,
                })
            }
            Err(e) => {
                counters.count_rejection(&e);
                tracing::debug!(device, error = %e, "skipping a frame while waiting for Welcome");
            }
        }
    };
    counters.messages_in.fetch_add(1, Ordering::Relaxed);
    // Dated by its first byte, like every other clock sample (see `SessionRx::frame_start_us`):
    // the host stamped it as its bytes began to leave.
    let received_end_us = clock.now_us();
    let welcome_received_us = received_end_us
        .saturating_sub(reader.last_frame_span as u64 * reader.link.byte_time_ns() / 1000);
    Ok(EdgeSession {
        tx: SessionTx {
            link: tx,
            sealer: Sealer::new(session_keys.edge_to_host, device),
            device,
            counters: counters.clone(),
        },
        rx: SessionRx {
            reader,
            opener,
            device,
            accepts_handshakes: false,
        },
        last_acked_seq: welcome.last_acked_seq,
        host_time_us: welcome.host_time_us,
        welcome_received_us,
    })
}

/// Host side: answers a box's Noise handshake with the host key, looks the proven box key up
/// in the registry and answers with a sealed Welcome carrying `last_acked_seq(device)` (the
/// resume point) or a sealed, generic Denied. A newer `HandshakeInit` restarts the pending
/// handshake; frames that do not verify are skipped. Failures are logged (warn) with the
/// claimed device id and the key's fingerprint. Gives up after [`HANDSHAKE_TIMEOUT`].
pub async fn host_handshake(
    link: Link,
    keys: &HostKeys,
    last_acked_seq: impl FnOnce(DeviceId) -> Option<u64>,
    clock: &SharedClock,
) -> Result<(Hello, HostSession), SessionError> {
    host_handshake_with_timeout(link, keys, last_acked_seq, clock, HANDSHAKE_TIMEOUT).await
}

/// [`host_handshake`] with an explicit time limit.
pub async fn host_handshake_with_timeout(
    link: Link,
    keys: &HostKeys,
    last_acked_seq: impl FnOnce(DeviceId) -> Option<u64>,
    clock: &SharedClock,
    timeout: Duration,
) -> Result<(Hello, HostSession), SessionError> {
    let peer = link.peer().to_string();
    let result = tokio::time::timeout(
        timeout,
        host_handshake_inner(link, keys, last_acked_seq, clock),
    )
    .await
    .unwrap_or(Err(SessionError::Timeout {
        peer: peer.clone(),
        timeout,
    }));
    if let Err(e) = &result {
        match e {
            SessionError::NotEnrolled { claimed, key } => {
                tracing::warn!(device = *claimed, key = %key, peer = %peer, "refused box")
            }
            _ => tracing::warn!(peer = %peer, error = %e, "handshake failed"),
        }
    }
    result
}

/// Decodes the Hello of a completed handshake and checks the registry: the sealers of the
/// new session, or `NotEnrolled` after sending the sealed Denied.
async fn accept(
    done: Completed,
    tx: &mut LinkTx,
    keys: &HostKeys,
    counters: &Arc<SessionCounters>,
) -> Result<(Hello, Sealer, Opener), SessionError> {
    let hello = match Message::decode_body(MessageKind::Hello, &done.hello)? {
        Message::Hello(h) => h,
        other => {
            return Err(SessionError::Unexpected {
                expected: "Hello",
                got: other.kind() as u8,
            })
        }
    };
    let device = hello.device;
    let mut sealer = Sealer::new(done.keys.host_to_edge, device);
    let opener = Opener::new(done.keys.edge_to_host, device);
    if keys.registry.device_for(&done.remote) != Some(device) {
        let denied = Message::Denied(Denied {
            reason: DENIED_REASON.into(),
        });
        let payload = sealer.seal(&denied)?;
        let mut wire = Vec::new();
        encode_frame(&payload, &mut wire)?;
        tx.send(&wire).await?;
        counters.messages_out.fetch_add(1, Ordering::Relaxed);
        return Err(SessionError::NotEnrolled {
            claimed: device,
            key: done.remote.fingerprint(),
        });
    }
    if hello.protocol_version != crate::PROTOCOL_VERSION {
        tracing::info!(
            device,
            version = hello.protocol_version,
            "device speaks another protocol version"
        );
    }
    Ok((hello, sealer, opener))
}

async fn host_handshake_inner(
    link: Link,
    keys: &HostKeys,
    last_acked_seq: impl FnOnce(DeviceId) -> Option<u64>,
    clock: &SharedClock,
) -> Result<(Hello, HostSession), SessionError> {
    let (mut tx, rx) = link.split();
    let counters = Arc::new(SessionCounters::default());
    let mut reader = FrameReader::new(rx, counters.clone());
    let mut pending: VecDeque<Responder> = VecDeque::new();
    let mut inits = 0;
    let done = loop {
        let payload = reader.next_payload().await?;
        if let Some(init) = handshake_body(&payload, MessageKind::HandshakeInit) {
            inits += 1;
            if inits > MAX_INITS {
                // Every init costs two X25519 operations: a peer that keeps sending them is
                // not a box retrying.
                return Err(SessionError::Unexpected {
                    expected: "at most 16 handshake inits per connection",
                    got: MessageKind::HandshakeInit as u8,
                });
            }
            match Responder::start(&keys.secret, &init) {
                Ok((responder, response)) => {
                    send_plain(
                        &mut tx,
                        &Message::HandshakeResponse(NoiseMessage { noise: response }),
                    )
                    .await?;
                    push_pending(&mut pending, responder);
                }
                Err(e) => {
                    counters.bad_tags.fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(error = %e, "a handshake init that does not verify: skipped");
                }
            }
            continue;
        }
        let Some(finish) = handshake_body(&payload, MessageKind::HandshakeFinish) else {
            counters.other_rejected.fetch_add(1, Ordering::Relaxed);
            continue;
        };
        match finish_any(&mut pending, &finish) {
            Some(Ok(done)) => break done,
            Some(Err(e)) => {
                counters.bad_tags.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(error = %e, "a handshake finish that does not verify: skipped");
            }
            None => {
                counters.other_rejected.fetch_add(1, Ordering::Relaxed);
            }
        }
    };
    let box_key = done.remote;
    let (hello, mut sealer, opener) = accept(done, &mut tx, keys, &counters).await?;
    let device = hello.device;
    let welcome = Message::Welcome(Welcome {
        last_acked_seq: last_acked_seq(device),
        host_time_us: clock.now_us(),
    });
    let payload = sealer.seal(&welcome)?;
    let mut session_tx = SessionTx {
        link: tx,
        sealer,
        device,
        counters: counters.clone(),
    };
    session_tx.send_sealed(&payload).await?;
    let rx = SessionRx {
        reader,
        opener,
        device,
        accepts_handshakes: true,
    };
    Ok((
        hello,
        HostSession {
            tx: session_tx,
            rx,
            device,
            box_key,
        },
    ))
}

/// A handshake run inside an established host session, on the same link: a box that
/// restarted on a serial line (which stays up) handshakes again. The old session goes on
/// until the new handshake completes and the registry accepts its key; then the halves are
/// switched to the new keys (and possibly another device) in place.
#[derive(Debug, Default)]
pub struct Renewal {
    pending: VecDeque<Responder>,
}

/// A completed renewal: the session now belongs to this Hello's device and key.
#[derive(Debug)]
pub struct Renewed {
    /// The new Hello.
    pub hello: Hello,
    /// The key the box proved.
    pub box_key: PublicKey,
}

impl Renewal {
    /// Feeds one handshake frame from [`SessionError::Handshake`]. `Ok(None)`: more to come;
    /// `Ok(Some(..))`: the session was switched (Welcome sent under the new keys); `Err`:
    /// this attempt failed (logged by the caller), the old session is untouched.
    pub async fn feed(
        &mut self,
        payload: &[u8],
        tx: &mut SessionTx,
        rx: &mut SessionRx,
        keys: &HostKeys,
        last_acked_seq: impl FnOnce(DeviceId) -> Option<u64>,
        clock: &SharedClock,
    ) -> Result<Option<Renewed>, SessionError> {
        if let Some(init) = handshake_body(payload, MessageKind::HandshakeInit) {
            let (responder, response) = Responder::start(&keys.secret, &init)?;
            send_plain(
                &mut tx.link,
                &Message::HandshakeResponse(NoiseMessage { noise: response }),
            )
            .await?;
            push_pending(&mut self.pending, responder);
            return Ok(None);
        }
        let Some(finish) = handshake_body(payload, MessageKind::HandshakeFinish) else {
            return Ok(None);
        };
        let done = match finish_any(&mut self.pending, &finish) {
            None => return Ok(None),
            Some(r) => r?,
        };
        self.pending.clear();
        let box_key = done.remote;
        let (hello, mut sealer, opener) = accept(done, &mut tx.link, keys, &tx.counters).await?;
        let device = hello.device;
        let welcome = Message::Welcome(Welcome {
            last_acked_seq: last_acked_seq(device),
            host_time_us: clock.now_us(),
        });
        let sealed = sealer.seal(&welcome)?;
        tx.sealer = sealer;
        tx.device = device;
        rx.opener = opener;
        rx.device = device;
        tx.send_sealed(&sealed).await?;
        Ok(Some(Renewed { hello, box_key }))
    }
}
