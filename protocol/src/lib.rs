//! The wire contract between camera boxes (`edge`) and the site office (`host`).
//!
//! Plain-data messages ([`messages`]), their versioned envelope ([`envelope`]), COBS + CRC
//! framing with a sans-IO streaming decoder ([`framing`]), per-box static keys and the Noise
//! XK handshake ([`noise`]), sealing of every frame after it ([`auth`]: ChaCha20-Poly1305,
//! explicit counters), and (feature `link`, on by default) the TCP and serial transports
//! ([`link`]) with the encrypted session on top ([`session`]). [`time`] holds the clock seam.
//!
//! # Using it (edge, host, simulator)
//!
//! ```text
//! edge:  let link = Link::connect_tcp("10.0.0.2:7700").await?      // or Link::open_serial(path, baud)?
//!        let s = edge_handshake(link, &box_keys, &hello, &clock).await?  // EdgeSession
//!        s.tx.send(&Message::Delivery(d)).await?                    // first: gaps that will never fill
//!        s.last_acked_seq                                           // resend buffered reports after it
//!        s.tx.send(&Message::FrameReport(r)).await?                 // SessionTx, own task
//!        s.rx.recv().await? -> Message::Ack / Bye                   // SessionRx, own task
//! host:  let listener = LinkListener::bind("0.0.0.0:7700").await?; let link = listener.accept().await?;
//!        let (hello, s) = host_handshake(link, &host_keys, |device| last_acked(device), &clock).await?;
//!        s.rx.recv().await? -> FrameReport / Health / Delivery / Bye; s.tx.send(&Message::Ack(..)).await?
//!        // Ack.seq = the durable, contiguous ack point; answer every Health with an Ack
//! progress: host → box Message::ElementRegions after each handshake (a site with a design
//!        model); box → host Message::ElementEvidence once per evidence pass and camera
//! both:  rx.recv() Err(e) with e.is_frame_rejection() → one frame rejected, keep going;
//!        any other Err → link gone, reconnect. rx.counters() / rx.stats() for health.
//! sim:   Link::memory_pair(64 << 10, "edge-1", "host") for two connected in-memory links;
//!        Link::from_stream(reader, writer, name) over any AsyncRead/AsyncWrite (fault injection);
//!        Link::from_blocking(read, write, name) over a pty master.
//! serial host: a line outlives the box: rx.recv() → Err(SessionError::Handshake { payload, .. })
//!        when the box starts a new handshake; Renewal::feed(&payload, &mut tx, &mut rx, ..)
//!        answers it beside the live session and switches the halves to the new keys only
//!        when it completes (Ok(Some(Renewed))). Nothing unsealed ends a session.
//! ```
//!
//! Gotcha (pty only): when a pty master closes, serialport reports BrokenPipe on the slave
//! even if bytes are still unread; keep the master open until the box is done reading.
//!
//! `box_keys` ([`session::BoxKeys`]) is what a box holds: its own static secret and the host's
//! public key. `host_keys` ([`session::HostKeys`]) is the host's secret and a
//! [`session::Registry`] of box public keys (a `HashMap<PublicKey, DeviceId>`, or the host's
//! live registry). The report `seq` inside [`FrameReport`] is the
//! box's own, persistent counter (host dedup and acks), u64, with deliberate gaps the box
//! declares in [`Delivery`]; it is independent of the session's frame counter, which restarts
//! with every handshake. Delivery is at-least-once with host dedup: an [`Ack`] means "durably
//! held up to here, contiguously", so the box resends anything lost on the link.
//!
//! # Wire format
//!
//! ```text
//! frame   = 0x00 ‖ COBS(payload ‖ CRC-32 LE) ‖ 0x00          (framing)
//! payload = header ‖ body                                     (handshake: no tag)
//!         | header ‖ ChaCha20-Poly1305(k_dir, nonce = 0u32 ‖ counter LE, ad = header, body) ‖ tag16
//! header  = version u8 ‖ kind u8 ‖ device varint ‖ counter varint ‖ time_us varint
//! body    = postcard encoding of the message struct (layouts in each message's docs)
//! ```
//!
//! Handshake frames (HandshakeInit, HandshakeResponse, HandshakeFinish: kinds 6–8, device 0,
//! counter 0) carry Noise messages and no tag; every other kind, including kinds unknown to
//! the reader, is sealed: its body is encrypted, its header (kind, device, counter, time) is
//! readable and authenticated. The seal costs the same 16 bytes the HMAC tag of protocol 2
//! did. Sizes (`cargo run -p protocol --example
//! wire_sizes`): a Detection is 10 bytes and its appearance descriptor (protocol 4) 2.5, a
//! FrameReport with 20 detections (and their descriptors) and 5 heat spots is at most 400
//! bytes on the wire including everything (386 typical, 395 worst case).
//!
//! # Evolution rule (how a newer peer adds fields without breaking an older one)
//!
//! postcard has no schema, so compatibility is by construction:
//!
//! 1. The header layout is frozen. The version byte says which body fields the writer
//!    knows; readers accept any version ≥ [`envelope::MIN_PROTOCOL_VERSION`].
//! 2. Fields are only ever **appended at the end of a top-level message body**, and the
//!    version is bumped. Readers decode with `postcard::take_from_bytes` and ignore the
//!    trailing bytes, so an old reader reads a newer body as the fields it knows. A newer
//!    reader seeing an older version byte knows the appended fields are absent.
//! 3. Structs nested inside a body (elements of a `Vec`, `CameraCalibration` inside
//!    `Hello`) are **frozen**: growing them would shift what follows. To extend them,
//!    append a parallel `Vec` (one entry per element) at the end of the top-level body.
//! 4. New message kinds get new kind bytes; an authentic frame of an unknown kind is
//!    counted ([`session::SessionCounters::unknown_kinds`]) and skipped. Kinds 22
//!    ([`ElementRegions`], host → box) and 23 ([`ElementEvidence`], box → host), construction
//!    progress, came this way without a version bump: an older box skips the regions and
//!    never sends evidence; an older host skips evidence.
//! 5. Enum variants are only appended; a reader rejects a body with an unknown variant
//!    (counted as a rejected frame), so a writer only sends a new variant once the reader's
//!    version is known to have it (from Hello.protocol_version).
//! 6. A removed message kind keeps its number reserved forever, so an old peer's frame of
//!    that kind is an unknown kind (rule 4), never misread as something new: 2, 3 and 5 (the
//!    shared-key handshake) and 19 (`Config`, host → box settings that no host ever sent; a
//!    box's settings come from the site file) are reserved.
//!
//! `tests/evolution.rs` checks this with a "newer peer" struct carrying extra fields.

pub mod auth;
pub mod envelope;
pub mod framing;
#[cfg(feature = "link")]
pub mod link;
pub mod messages;
pub mod noise;
#[cfg(feature = "link")]
pub mod session;
pub mod time;

pub use envelope::{Header, Message, MessageKind};
pub use framing::{DecoderStats, FrameDecoder, MAX_FRAME_LEN};
pub use messages::*;
pub use noise::{PublicKey, SecretKey};

/// Version of the wire protocol spoken by this build; sent in `Hello` and in every envelope.
///
/// 2: report seqs are u64 (same varint bytes below 2^32), [`Delivery`] (kind 21), and acks
/// that mean "durably held, contiguously". 3: per-box static keys and the Noise XK handshake
/// ([`noise`]), encrypted frames; the shared-key handshake of 1 and 2 is gone. 4: one
/// [`Appearance`] per detection appended to [`FrameReport`] (a 3 body reads with none).
pub const PROTOCOL_VERSION: u8 = 4;
