//! Authenticated sessions over a [`Link`]: the handshake of [`crate::auth`] with timeouts,
//! then [`SessionTx::send`] / [`SessionRx::recv`] that do envelope, MAC, counters and
//! framing. The halves are independent (send acks from one task while another receives).
//!
//! ```no_run
//! # async fn demo(key: protocol::DeviceKey, hello: protocol::Hello, clock: protocol::time::SharedClock)
//! # -> Result<(), protocol::session::SessionError> {
//! use protocol::{link::Link, session::edge_handshake, Message};
//! let link = Link::connect_tcp("127.0.0.1:7700").await?;
//! let session = edge_handshake(link, &key, &hello, &clock).await?;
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

use crate::auth::{random_nonce, AuthError, DeviceKey, KeyStore, Opener, Sealer, Transcript};
use crate::envelope::{
    decode_plain, encode_plain, kind_is_authenticated, EnvelopeError, Header, Message, MessageKind,
};
use crate::framing::{encode_frame, DecoderStats, FrameDecoder, FrameError};
use crate::link::{Link, LinkError, LinkRx, LinkTx};
use crate::messages::{Challenge, DeviceId, Hello, Proof, Refused, Welcome};
use crate::time::SharedClock;
use crate::PROTOCOL_VERSION;

/// Default limit for a whole handshake.
pub const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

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
    /// The host refused this box (wrong key, unknown device, version).
    #[error("host refused the session: {reason}")]
    Refused {
        /// The host's reason.
        reason: String,
    },
    /// The device in Hello is not in the key store.
    #[error("unknown device {device}")]
    UnknownDevice {
        /// The device id claimed.
        device: DeviceId,
    },
    /// The edge's proof did not verify: it does not hold the provisioned key.
    #[error("device {device} failed the key proof (wrong key)")]
    BadProof {
        /// The device id claimed.
        device: DeviceId,
    },
    /// The Welcome's tag did not verify: the host does not hold this device's key.
    #[error("host failed to prove the key of device {device}")]
    HostNotAuthentic {
        /// This box's device id.
        device: DeviceId,
    },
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
    /// A new Hello arrived inside the session: the box restarted on a link that stayed up
    /// (serial). The session is over; run the host handshake again on the link (the box
    /// retries its Hello after its handshake timeout).
    #[error("device {device} started a new handshake inside the session")]
    PeerRestarted {
        /// The device of this session.
        device: DeviceId,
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
    queue: VecDeque<Vec<u8>>,
    buf: Box<[u8]>,
    counters: Arc<SessionCounters>,
}

impl FrameReader {
    fn new(link: LinkRx, counters: Arc<SessionCounters>) -> Self {
        Self {
            link,
            decoder: FrameDecoder::new(),
            queue: VecDeque::new(),
            buf: vec![0u8; READ_CHUNK].into_boxed_slice(),
            counters,
        }
    }

    /// The next CRC-valid payload. Cancel-safe.
    async fn next_payload(&mut self) -> Result<Vec<u8>, LinkError> {
        loop {
            if let Some(p) = self.queue.pop_front() {
                return Ok(p);
            }
            let n = self.link.recv(&mut self.buf).await?;
            let queue = &mut self.queue;
            self.decoder
                .push(&self.buf[..n], |p| queue.push_back(p.to_vec()));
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
        let mut wire = Vec::with_capacity(payload.len() + payload.len() / 254 + 8);
        encode_frame(&payload, &mut wire)?;
        self.link.send(&wire).await?;
        self.counters.messages_out.fetch_add(1, Ordering::Relaxed);
        self.counters
            .bytes_out
            .fetch_add(wire.len() as u64, Ordering::Relaxed);
        Ok(())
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
            Err(AuthError::NotAuthenticated { kind }) if kind == MessageKind::Hello as u8 => {
                tracing::info!(
                    device = self.device,
                    "new Hello inside the session: peer restarted"
                );
                Err(SessionError::PeerRestarted {
                    device: self.device,
                })
            }
            Err(e) => {
                self.reader.counters.count_rejection(&e);
                tracing::debug!(device = self.device, error = %e, "frame rejected");
                Err(SessionError::Rejected(e))
            }
        }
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

/// Gives the link back from a session's halves (after [`SessionError::PeerRestarted`] on a
/// serial line, to run [`host_handshake`] again on the same port). Bytes of a partly
/// received frame are discarded.
pub fn into_link(tx: SessionTx, rx: SessionRx) -> Link {
    Link {
        tx: tx.link,
        rx: rx.reader.link,
    }
}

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
    /// Box clock when Welcome arrived, UTC µs (with `host_time_us`: a first clock offset).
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
}

async fn send_plain(
    link: &mut LinkTx,
    message: &Message,
    device: DeviceId,
) -> Result<Vec<u8>, SessionError> {
    let payload = encode_plain(message, device, 0)?;
    let mut wire = Vec::new();
    encode_frame(&payload, &mut wire)?;
    link.send(&wire).await?;
    Ok(payload)
}

/// Next handshake payload with a readable header. Authenticated frames other than Welcome
/// are leftovers of a previous session on the same line (a serial link survives a box
/// restart) and are skipped; Welcome is returned raw for the caller to open.
async fn next_handshake(reader: &mut FrameReader) -> Result<(Vec<u8>, Header), SessionError> {
    loop {
        let payload = reader.next_payload().await?;
        match Header::decode(&payload) {
            Ok((header, _))
                if kind_is_authenticated(header.kind)
                    && header.kind != MessageKind::Welcome as u8 =>
            {
                tracing::debug!(
                    kind = header.kind,
                    "skipping a stale session frame during the handshake"
                )
            }
            Ok((header, _)) => return Ok((payload, header)),
            Err(e) => tracing::debug!(error = %e, "dropping undecodable handshake frame"),
        }
    }
}

/// Box side: sends `hello`, answers the challenge with a proof of `key`, verifies the host's
/// Welcome. Gives up after [`HANDSHAKE_TIMEOUT`].
pub async fn edge_handshake(
    link: Link,
    key: &DeviceKey,
    hello: &Hello,
    clock: &SharedClock,
) -> Result<EdgeSession, SessionError> {
    edge_handshake_with_timeout(link, key, hello, clock, HANDSHAKE_TIMEOUT).await
}

/// [`edge_handshake`] with an explicit time limit.
pub async fn edge_handshake_with_timeout(
    link: Link,
    key: &DeviceKey,
    hello: &Hello,
    clock: &SharedClock,
    timeout: Duration,
) -> Result<EdgeSession, SessionError> {
    let peer = link.peer().to_string();
    tokio::time::timeout(timeout, edge_handshake_inner(link, key, hello, clock))
        .await
        .unwrap_or(Err(SessionError::Timeout { peer, timeout }))
}

async fn edge_handshake_inner(
    link: Link,
    key: &DeviceKey,
    hello: &Hello,
    clock: &SharedClock,
) -> Result<EdgeSession, SessionError> {
    let device = hello.device;
    let (mut tx, rx) = link.split();
    let counters = Arc::new(SessionCounters::default());
    let mut reader = FrameReader::new(rx, counters.clone());
    let hello_payload = send_plain(&mut tx, &Message::Hello(hello.clone()), device).await?;

    let (payload, header) = next_handshake(&mut reader).await?;
    let host_nonce = match decode_plain(&payload) {
        Ok((_, Message::Challenge(Challenge { host_nonce }))) => host_nonce,
        Ok((_, Message::Refused(Refused { reason }))) => {
            return Err(SessionError::Refused { reason })
        }
        _ => {
            return Err(SessionError::Unexpected {
                expected: "Challenge",
                got: header.kind,
            })
        }
    };
    let edge_nonce = random_nonce();
    let transcript = Transcript::new(&hello_payload, host_nonce, edge_nonce);
    let proof = Proof {
        edge_nonce,
        mac: transcript.edge_proof(key),
    };
    send_plain(&mut tx, &Message::Proof(proof), device).await?;
    let keys = transcript.session_keys(key);
    let mut opener = Opener::new(keys.host_to_edge, device);

    let (payload, header) = next_handshake(&mut reader).await?;
    if header.kind == MessageKind::Refused as u8 {
        if let Ok((_, Message::Refused(Refused { reason }))) = decode_plain(&payload) {
            return Err(SessionError::Refused { reason });
        }
    }
    if header.kind != MessageKind::Welcome as u8 {
        return Err(SessionError::Unexpected {
            expected: "Welcome",
            got: header.kind,
        });
    }
    let welcome = match opener.open(&payload) {
        Ok((_, Message::Welcome(w))) => w,
        Ok((h, _)) => {
            return Err(SessionError::Unexpected {
                expected: "Welcome",
                got: h.kind,
            })
        }
        Err(AuthError::BadTag { .. }) => return Err(SessionError::HostNotAuthentic { device }),
        Err(e) => return Err(SessionError::Rejected(e)),
    };
    counters.messages_in.fetch_add(1, Ordering::Relaxed);
    Ok(EdgeSession {
        tx: SessionTx {
            link: tx,
            sealer: Sealer::new(keys.edge_to_host, device),
            device,
            counters: counters.clone(),
        },
        rx: SessionRx {
            reader,
            opener,
            device,
        },
        last_acked_seq: welcome.last_acked_seq,
        host_time_us: welcome.host_time_us,
        welcome_received_us: clock.now_us(),
    })
}

/// Host side: reads Hello, challenges, checks the proof against `keys`, answers Welcome with
/// `last_acked_seq(device)` (the resume point) or Refused. Refusals are logged (warn) with
/// the device id. Gives up after [`HANDSHAKE_TIMEOUT`].
pub async fn host_handshake<K: KeyStore + ?Sized>(
    link: Link,
    keys: &K,
    last_acked_seq: impl FnOnce(DeviceId) -> Option<u64>,
    clock: &SharedClock,
) -> Result<(Hello, HostSession), SessionError> {
    host_handshake_with_timeout(link, keys, last_acked_seq, clock, HANDSHAKE_TIMEOUT).await
}

/// [`host_handshake`] with an explicit time limit.
pub async fn host_handshake_with_timeout<K: KeyStore + ?Sized>(
    link: Link,
    keys: &K,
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
            SessionError::UnknownDevice { device } | SessionError::BadProof { device } => {
                tracing::warn!(device = *device, peer = %peer, error = %e, "refused device")
            }
            _ => tracing::warn!(peer = %peer, error = %e, "handshake failed"),
        }
    }
    result
}

async fn host_handshake_inner<K: KeyStore + ?Sized>(
    link: Link,
    keys: &K,
    last_acked_seq: impl FnOnce(DeviceId) -> Option<u64>,
    clock: &SharedClock,
) -> Result<(Hello, HostSession), SessionError> {
    let (mut tx, rx) = link.split();
    let counters = Arc::new(SessionCounters::default());
    let mut reader = FrameReader::new(rx, counters.clone());

    let (hello_payload, header) = next_handshake(&mut reader).await?;
    let hello = match decode_plain(&hello_payload) {
        Ok((_, Message::Hello(h))) => h,
        _ => {
            return Err(SessionError::Unexpected {
                expected: "Hello",
                got: header.kind,
            })
        }
    };
    let device = hello.device;
    let refuse = |reason: String| Message::Refused(Refused { reason });
    if header.device != device {
        send_plain(
            &mut tx,
            &refuse("header device differs from Hello".into()),
            device,
        )
        .await?;
        return Err(SessionError::Unexpected {
            expected: "Hello of the header's device",
            got: header.kind,
        });
    }
    let Some(key) = keys.key_for(device) else {
        send_plain(&mut tx, &refuse(format!("unknown device {device}")), device).await?;
        return Err(SessionError::UnknownDevice { device });
    };
    let host_nonce = random_nonce();
    send_plain(
        &mut tx,
        &Message::Challenge(Challenge { host_nonce }),
        device,
    )
    .await?;

    let (payload, header) = next_handshake(&mut reader).await?;
    let proof = match decode_plain(&payload) {
        Ok((_, Message::Proof(p))) => p,
        _ => {
            return Err(SessionError::Unexpected {
                expected: "Proof",
                got: header.kind,
            })
        }
    };
    let transcript = Transcript::new(&hello_payload, host_nonce, proof.edge_nonce);
    if !transcript.verify_edge_proof(&key, &proof.mac) {
        send_plain(
            &mut tx,
            &refuse(format!("device {device}: key proof failed")),
            device,
        )
        .await?;
        return Err(SessionError::BadProof { device });
    }
    let session_keys = transcript.session_keys(&key);
    let mut session_tx = SessionTx {
        link: tx,
        sealer: Sealer::new(session_keys.host_to_edge, device),
        device,
        counters: counters.clone(),
    };
    let welcome = Welcome {
        last_acked_seq: last_acked_seq(device),
        host_time_us: clock.now_us(),
    };
    session_tx.send(&Message::Welcome(welcome)).await?;
    if hello.protocol_version != PROTOCOL_VERSION {
        tracing::info!(
            device,
            version = hello.protocol_version,
            "device speaks another protocol version"
        );
    }
    let rx = SessionRx {
        reader,
        opener: Opener::new(session_keys.edge_to_host, device),
        device,
    };
    Ok((
        hello,
        HostSession {
            tx: session_tx,
            rx,
            device,
        },
    ))
}
