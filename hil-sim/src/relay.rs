//! Fault-injecting relays between a virtual box and the host, on real links: a TCP relay on
//! 127.0.0.1 and a serial relay between two real pseudo-terminal pairs. They carry the bytes
//! unchanged except for the scenario's faults (link drop, corrupted bytes, delay, bandwidth
//! limit) and, on the side, parse the frames (protocol framing and envelope) to count what
//! crossed the wire: FrameReport bytes and detections, report sequence numbers, acks.
//! With a message tap ([`Relay::set_message_tap`]) every decoded message of either
//! direction is also handed out as a [`TappedMessage`] (what `hil-sim record` writes).

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use protocol::framing::{encode_frame, FrameDecoder};
use protocol::time::SharedClock;
use protocol::{CameraKind, DeviceId, Header, Message, MessageKind};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

use crate::scenario::FaultSpec;

/// Errors of the relays.
#[derive(Debug, thiserror::Error)]
pub enum RelayError {
    /// Binding or accepting on the relay's TCP port failed.
    #[error("relay for box {box_id}: {action}: {source}")]
    Tcp {
        box_id: u16,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    /// A pseudo-terminal could not be created or configured.
    #[error("relay for box {box_id}: pseudo-terminal: {source}")]
    Pty {
        box_id: u16,
        #[source]
        source: nix::Error,
    },
    /// A relay thread could not be started.
    #[error("relay for box {box_id}: cannot start a thread: {source}")]
    Thread {
        box_id: u16,
        #[source]
        source: std::io::Error,
    },
}

/// Length of the authentication tag after every sealed body (protocol::auth).
const TAG_LEN: usize = 16;

/// What crossed one box's link, counted by the relay.
#[derive(Debug, Default)]
pub struct LinkStats {
    /// Bytes box → host (including retransmissions and corrupted ones).
    pub bytes_up: AtomicU64,
    /// Bytes host → box.
    pub bytes_down: AtomicU64,
    /// FrameReport frames box → host (with retransmissions).
    pub report_frames: AtomicU64,
    /// Wire bytes of FrameReport frames (header, body, tag, CRC, COBS, delimiter).
    pub report_bytes: AtomicU64,
    /// Wire bytes of RGB FrameReport frames (the ones that carry detections).
    pub rgb_report_bytes: AtomicU64,
    /// Detections in RGB FrameReport frames.
    pub rgb_detections: AtomicU64,
    /// Bytes the relay flipped.
    pub corrupted_bytes: AtomicU64,
    /// Connections the relay dropped or refused because of a disconnect fault.
    pub drops: AtomicU64,
    /// Highest cumulative ack seen host → box.
    pub max_ack: AtomicU64,
    /// Whether any ack was seen.
    pub acked_any: AtomicBool,
    /// The host sent `Denied`.
    pub refused: AtomicBool,
    /// Distinct FrameReport sequence numbers seen box → host.
    pub seqs: Mutex<BTreeSet<u64>>,
    /// Messages handed to the message tap.
    pub messages_tapped: AtomicU64,
    /// Messages the message tap had no room for (dropped, not recorded).
    pub messages_tap_dropped: AtomicU64,
}

/// Which way a message crossed the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Direction {
    /// Box → host (Hello, Proof, FrameReport, Health, Bye).
    Up,
    /// Host → box (HandshakeResponse, Welcome, Denied, Ack, Config, Bye).
    Down,
}

/// One message as the relay saw it cross the link, before any injected corruption.
#[derive(Debug, Clone, PartialEq)]
pub struct TappedMessage {
    /// The box whose link carried it.
    pub box_id: DeviceId,
    /// Which way it went.
    pub direction: Direction,
    /// Simulated time the relay read its last byte off the sender's side, UTC µs: the send
    /// time as near as the wire shows it (delay and bandwidth faults apply after).
    pub relay_time_us: u64,
    /// Its envelope header (counter, the sender's timestamp).
    pub header: Header,
    /// The decoded body.
    pub message: Message,
}

/// Where a relay hands its tapped messages (bounded: a full tap drops and counts).
pub type MessageTap = std::sync::mpsc::SyncSender<TappedMessage>;

impl LinkStats {
    /// Distinct reports that crossed the link.
    pub fn reports_seen(&self) -> u64 {
        self.seqs.lock().map(|s| s.len() as u64).unwrap_or(0)
    }

    /// Distinct reports covered by the host's cumulative acks.
    pub fn reports_acked(&self) -> u64 {
        if !self.acked_any.load(Ordering::Relaxed) {
            return 0;
        }
        let max = self.max_ack.load(Ordering::Relaxed);
        self.seqs
            .lock()
            .map(|s| s.range(..=max).count() as u64)
            .unwrap_or(0)
    }
}

/// The link faults of one box, in simulated seconds.
#[derive(Debug, Clone, Default)]
pub struct LinkFaults {
    /// `[from, to)` windows with the link down.
    pub down_s: Vec<[f64; 2]>,
    /// `(at, count)`: flip `count` bytes box → host starting at `at` (one every 97 bytes).
    pub corrupt: Vec<(f64, u32)>,
    /// `([from, to), delay_ms)`: hold every chunk back.
    pub delay: Vec<([f64; 2], u64)>,
    /// Bandwidth limit, bytes per simulated second.
    pub bandwidth_bytes_s: Option<u64>,
    /// `([from, to), rate)`: flip each byte box → host with probability `rate`.
    pub byte_errors: Vec<([f64; 2], f64)>,
    /// TCP connections open at any of these times go half-open for good.
    pub half_open_s: Vec<f64>,
}

impl LinkFaults {
    /// The link faults of box `box_id` from a scenario's fault list.
    pub fn for_box(faults: &[FaultSpec], box_id: u16, bandwidth_bytes_s: Option<u64>) -> Self {
        let mut out = LinkFaults {
            bandwidth_bytes_s,
            ..Default::default()
        };
        for f in faults.iter().filter(|f| f.box_id() == box_id) {
            match f {
                FaultSpec::Disconnect {
                    at_s, duration_s, ..
                } => out.down_s.push([*at_s, at_s + duration_s]),
                FaultSpec::Corrupt { at_s, count, .. } => out.corrupt.push((*at_s, *count)),
                FaultSpec::ByteErrors {
                    at_s,
                    duration_s,
                    rate,
                    ..
                } => out
                    .byte_errors
                    .push(([*at_s, at_s + duration_s], rate.clamp(0.0, 1.0))),
                FaultSpec::HalfOpen { at_s, .. } => out.half_open_s.push(*at_s),
                FaultSpec::Delay {
                    at_s,
                    duration_s,
                    delay_ms,
                    ..
                } => out.delay.push(([*at_s, at_s + duration_s], *delay_ms)),
                _ => {}
            }
        }
        out
    }

    fn is_down(&self, t_s: f64) -> bool {
        self.down_s.iter().any(|[a, b]| t_s >= *a && t_s < *b)
    }

    fn byte_error_rate(&self, t_s: f64) -> f64 {
        self.byte_errors
            .iter()
            .filter(|([a, b], _)| t_s >= *a && t_s < *b)
            .map(|(_, r)| *r)
            .fold(0.0, f64::max)
    }

    /// Whether a connection opened at `opened_s` is half-open at `t_s`.
    fn is_half_open(&self, opened_s: f64, t_s: f64) -> bool {
        self.half_open_s.iter().any(|h| opened_s <= *h && t_s >= *h)
    }

    fn delay_ms(&self, t_s: f64) -> u64 {
        self.delay
            .iter()
            .filter(|([a, b], _)| t_s >= *a && t_s < *b)
            .map(|(_, d)| *d)
            .max()
            .unwrap_or(0)
    }
}

/// Shared state of one relay (both directions).
#[derive(Debug)]
struct RelayCore {
    box_id: u16,
    faults: LinkFaults,
    clock: SharedClock,
    start_us: u64,
    speed: f64,
    stats: Arc<LinkStats>,
    /// Bytes still to corrupt and the spacing counter.
    corrupt_left: Mutex<(u32, u32)>,
    /// Bytes seen by the byte-error burst (its deterministic random stream).
    noise_counter: AtomicU64,
    corrupt_armed: Mutex<Vec<bool>>,
    up_decoder: Mutex<FrameDecoder>,
    down_decoder: Mutex<FrameDecoder>,
    tap: Mutex<Option<MessageTap>>,
    /// The current session's keys, from the box's key log (frames are sealed).
    keys: Mutex<Option<protocol::noise::TransportKeys>>,
    stop: AtomicBool,
}

impl RelayCore {
    fn new(
        box_id: u16,
        faults: LinkFaults,
        clock: SharedClock,
        start_us: u64,
        speed: f64,
    ) -> Arc<Self> {
        let armed = vec![false; faults.corrupt.len()];
        Arc::new(Self {
            box_id,
            faults,
            clock,
            start_us,
            speed,
            stats: Arc::new(LinkStats::default()),
            corrupt_left: Mutex::new((0, 0)),
            noise_counter: AtomicU64::new(0),
            corrupt_armed: Mutex::new(armed),
            up_decoder: Mutex::new(FrameDecoder::new()),
            down_decoder: Mutex::new(FrameDecoder::new()),
            tap: Mutex::new(None),
            keys: Mutex::new(None),
            stop: AtomicBool::new(false),
        })
    }

    fn now_s(&self) -> f64 {
        (self.clock.now_us() as f64 - self.start_us as f64) / 1e6
    }

    fn wall(&self, sim_s: f64) -> Duration {
        Duration::from_secs_f64((sim_s / self.speed).max(0.0))
    }

    /// Counts and faults a chunk going box → host; returns what to forward.
    fn up(&self, chunk: &[u8]) -> Vec<u8> {
        self.stats
            .bytes_up
            .fetch_add(chunk.len() as u64, Ordering::Relaxed);
        let key = self.key(Direction::Up);
        if let Ok(mut dec) = self.up_decoder.lock() {
            let stats = &self.stats;
            dec.push(chunk, |payload| {
                account_up(stats, payload, key.as_ref());
                self.tap_payload(Direction::Up, payload);
            });
        }
        let mut out = chunk.to_vec();
        let t = self.now_s();
        if let (Ok(mut armed), Ok(mut left)) = (self.corrupt_armed.lock(), self.corrupt_left.lock())
        {
            for (i, (at, count)) in self.faults.corrupt.iter().enumerate() {
                if !armed[i] && t >= *at {
                    armed[i] = true;
                    left.0 += count;
                }
            }
            for b in out.iter_mut() {
                if left.0 == 0 {
                    break;
                }
                left.1 += 1;
                if left.1 % 97 == 0 {
                    *b ^= 0x5A;
                    left.0 -= 1;
                    self.stats.corrupted_bytes.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        let rate = self.faults.byte_error_rate(t);
        if rate > 0.0 {
            for b in out.iter_mut() {
                let k = self.noise_counter.fetch_add(1, Ordering::Relaxed);
                let u = splitmix64(k ^ (u64::from(self.box_id) << 48));
                if ((u >> 11) as f64 / (1u64 << 53) as f64) < rate {
                    *b ^= 1 << (u & 7);
                    self.stats.corrupted_bytes.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        out
    }

    /// Counts a chunk going host → box.
    fn down(&self, chunk: &[u8]) {
        self.stats
            .bytes_down
            .fetch_add(chunk.len() as u64, Ordering::Relaxed);
        let key = self.key(Direction::Down);
        if let Ok(mut dec) = self.down_decoder.lock() {
            let stats = &self.stats;
            dec.push(chunk, |payload| {
                account_down(stats, payload, key.as_ref());
                self.tap_payload(Direction::Down, payload);
            });
        }
    }

    /// The direction's key of the current session, if the box logged one.
    fn key(&self, direction: Direction) -> Option<[u8; 32]> {
        let keys = self.keys.lock().ok()?;
        keys.as_ref().map(|k| match direction {
            Direction::Up => k.edge_to_host,
            Direction::Down => k.host_to_edge,
        })
    }

    /// Hands one frame payload to the message tap, if any, decoded (unsealed with the
    /// logged session key).
    fn tap_payload(&self, direction: Direction, payload: &[u8]) {
        if self.tap.lock().map_or(true, |g| g.is_none()) {
            return;
        }
        let Some((header, message)) = decode_payload(payload, self.key(direction).as_ref()) else {
            return;
        };
        self.tap_message(direction, header, message);
    }

    /// Hands one decoded message to the message tap, if any.
    fn tap_message(&self, direction: Direction, header: Header, message: Message) {
        let Ok(guard) = self.tap.lock() else { return };
        let Some(tap) = guard.as_ref() else { return };
        let tapped = TappedMessage {
            box_id: self.box_id,
            direction,
            relay_time_us: self.clock.now_us(),
            header,
            message,
        };
        if tap.try_send(tapped).is_ok() {
            self.stats.messages_tapped.fetch_add(1, Ordering::Relaxed);
        } else {
            self.stats
                .messages_tap_dropped
                .fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Wall time to wait before forwarding `n` bytes (bandwidth and delay faults).
    fn hold(&self, n: usize) -> Duration {
        let t = self.now_s();
        let mut sim_s = self.faults.delay_ms(t) as f64 / 1e3;
        if let Some(bw) = self.faults.bandwidth_bytes_s {
            sim_s += n as f64 / bw.max(1) as f64;
        }
        self.wall(sim_s)
    }
}

fn account_up(stats: &LinkStats, payload: &[u8], key: Option<&[u8; 32]>) {
    let Ok((header, rest)) = Header::decode(payload) else {
        return;
    };
    if header.kind != MessageKind::FrameReport as u8 || rest.len() < TAG_LEN {
        return;
    }
    let mut wire = Vec::with_capacity(payload.len() + 8);
    if encode_frame(payload, &mut wire).is_err() {
        return;
    }
    let n = wire.len() as u64;
    stats.report_frames.fetch_add(1, Ordering::Relaxed);
    stats.report_bytes.fetch_add(n, Ordering::Relaxed);
    if let Some((_, Message::FrameReport(r))) = decode_payload(payload, key) {
        if r.camera == CameraKind::Rgb {
            stats.rgb_report_bytes.fetch_add(n, Ordering::Relaxed);
            stats
                .rgb_detections
                .fetch_add(r.detections.len() as u64, Ordering::Relaxed);
        }
        if let Ok(mut s) = stats.seqs.lock() {
            s.insert(r.seq);
        }
    }
}

/// Header and body of one frame payload: plain handshake frames as they are, sealed ones
/// opened with the direction's session `key` (from the box's key log; `None` if no key).
pub fn decode_payload(payload: &[u8], key: Option<&[u8; 32]>) -> Option<(Header, Message)> {
    let (header, rest) = Header::decode(payload).ok()?;
    let kind = MessageKind::from_u8(header.kind)?;
    if kind.is_authenticated() {
        return protocol::auth::unseal(key?, payload).ok();
    }
    let message = Message::decode_body(kind, rest).ok()?;
    Some((header, message))
}

fn account_down(stats: &LinkStats, payload: &[u8], key: Option<&[u8; 32]>) {
    let Ok((header, _)) = Header::decode(payload) else {
        return;
    };
    if header.kind == MessageKind::Denied as u8 {
        stats.refused.store(true, Ordering::Relaxed);
        return;
    }
    if header.kind != MessageKind::Ack as u8 {
        return;
    }
    if let Some((_, Message::Ack(a))) = decode_payload(payload, key) {
        stats.max_ack.fetch_max(a.seq, Ordering::Relaxed);
        stats.acked_any.store(true, Ordering::Relaxed);
    }
}

/// A running relay; dropping it does not stop it, [`Relay::stop`] does.
#[derive(Debug, Clone)]
pub struct Relay {
    core: Arc<RelayCore>,
    /// Where the box connects: `127.0.0.1:port` for TCP, a pty slave path for serial.
    pub box_endpoint: String,
    /// Serial only: the pty slave path the host opens.
    pub host_endpoint: Option<PathBuf>,
}

impl Relay {
    /// Counters of this link.
    pub fn stats(&self) -> Arc<LinkStats> {
        self.core.stats.clone()
    }

    /// The key log to give the box: the relay reads its sealed frames with the logged keys.
    pub fn key_log(&self) -> protocol::session::KeyLog {
        let core = self.core.clone();
        protocol::session::KeyLog(Arc::new(move |hello, keys| {
            if let Ok(mut k) = core.keys.lock() {
                *k = Some(keys.clone());
            }
            // The Hello crosses the wire encrypted inside the handshake's last message.
            let message = Message::Hello(hello.clone());
            let header = Header::for_message(&message, hello.device, 0);
            core.tap_message(Direction::Up, header, message);
        }))
    }

    /// From now on, every message crossing this link (both ways) is also sent to `tap`.
    pub fn set_message_tap(&self, tap: MessageTap) {
        if let Ok(mut slot) = self.core.tap.lock() {
            *slot = Some(tap);
        }
    }

    /// Stops forwarding (threads and tasks end within a few milliseconds).
    pub fn stop(&self) {
        self.core.stop.store(true, Ordering::Relaxed);
        // Release the tap now, so its receiver ends even while a pump winds down.
        if let Ok(mut slot) = self.core.tap.lock() {
            *slot = None;
        }
    }

    /// Starts a TCP relay on 127.0.0.1 (an ephemeral port) towards the host at `host_addr`.
    /// Must be called inside a tokio runtime.
    pub async fn tcp(
        box_id: u16,
        host_addr: std::net::SocketAddr,
        faults: LinkFaults,
        clock: SharedClock,
        start_us: u64,
        speed: f64,
    ) -> Result<Self, RelayError> {
        let listener =
            TcpListener::bind("127.0.0.1:0")
                .await
                .map_err(|source| RelayError::Tcp {
                    box_id,
                    action: "bind",
                    source,
                })?;
        let local = listener.local_addr().map_err(|source| RelayError::Tcp {
            box_id,
            action: "local_addr",
            source,
        })?;
        let core = RelayCore::new(box_id, faults, clock, start_us, speed);
        let c = core.clone();
        tokio::spawn(async move {
            loop {
                if c.stop.load(Ordering::Relaxed) {
                    return;
                }
                let accepted =
                    tokio::time::timeout(Duration::from_millis(50), listener.accept()).await;
                let Ok(Ok((inbound, _))) = accepted else {
                    continue;
                };
                if c.faults.is_down(c.now_s()) {
                    c.stats.drops.fetch_add(1, Ordering::Relaxed);
                    drop(inbound);
                    continue;
                }
                let Ok(outbound) = TcpStream::connect(host_addr).await else {
                    tracing::warn!(box_id = c.box_id, %host_addr, "relay cannot reach the host");
                    continue;
                };
                let _ = inbound.set_nodelay(true);
                let _ = outbound.set_nodelay(true);
                tokio::spawn(pump_tcp(c.clone(), inbound, outbound));
            }
        });
        Ok(Self {
            core,
            box_endpoint: local.to_string(),
            host_endpoint: None,
        })
    }

    /// Starts a serial relay between two pseudo-terminal pairs: the box opens
    /// [`Relay::box_endpoint`], the host opens [`Relay::host_endpoint`].
    pub fn serial(
        box_id: u16,
        faults: LinkFaults,
        clock: SharedClock,
        start_us: u64,
        speed: f64,
    ) -> Result<Self, RelayError> {
        let (box_master, box_path, box_slave) = open_pty(box_id)?;
        let (host_master, host_path, host_slave) = open_pty(box_id)?;
        let core = RelayCore::new(box_id, faults, clock, start_us, speed);
        let box_r = std::fs::File::from(box_master);
        let host_r = std::fs::File::from(host_master);
        let clone = |f: &std::fs::File| {
            f.try_clone()
                .map_err(|source| RelayError::Thread { box_id, source })
        };
        let box_w = clone(&box_r)?;
        let host_w = clone(&host_r)?;
        let up = core.clone();
        let down = core.clone();
        // The slaves stay open in the relay so the masters never see a hang-up while a box
        // reboots and reopens its port.
        let keep = Arc::new((box_slave, host_slave));
        let keep2 = keep.clone();
        std::thread::Builder::new()
            .name(format!("relay-up-{box_id}"))
            .spawn(move || {
                let _keep = keep;
                pump_serial(&up, box_r, host_w, true)
            })
            .map_err(|source| RelayError::Thread { box_id, source })?;
        std::thread::Builder::new()
            .name(format!("relay-down-{box_id}"))
            .spawn(move || {
                let _keep = keep2;
                pump_serial(&down, host_r, box_w, false)
            })
            .map_err(|source| RelayError::Thread { box_id, source })?;
        Ok(Self {
            core,
            box_endpoint: box_path.to_string_lossy().into_owned(),
            host_endpoint: Some(host_path),
        })
    }
}

fn open_pty(box_id: u16) -> Result<(OwnedFd, PathBuf, OwnedFd), RelayError> {
    use nix::sys::termios;
    let pty = nix::pty::openpty(None, None).map_err(|source| RelayError::Pty { box_id, source })?;
    let mut t =
        termios::tcgetattr(&pty.slave).map_err(|source| RelayError::Pty { box_id, source })?;
    termios::cfmakeraw(&mut t);
    termios::tcsetattr(&pty.slave, termios::SetArg::TCSANOW, &t)
        .map_err(|source| RelayError::Pty { box_id, source })?;
    let path =
        nix::unistd::ttyname(&pty.slave).map_err(|source| RelayError::Pty { box_id, source })?;
    // Non-blocking master so the pump threads can notice `stop`.
    let fd = pty.master.as_raw_fd();
    let flags = nix::fcntl::fcntl(fd, nix::fcntl::FcntlArg::F_GETFL)
        .map_err(|source| RelayError::Pty { box_id, source })?;
    let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(fd, nix::fcntl::FcntlArg::F_SETFL(flags))
        .map_err(|source| RelayError::Pty { box_id, source })?;
    Ok((pty.master, path, pty.slave))
}

fn write_all_nonblocking(w: &mut std::fs::File, mut buf: &[u8], core: &RelayCore) {
    while !buf.is_empty() && !core.stop.load(Ordering::Relaxed) {
        match w.write(buf) {
            Ok(0) => return,
            Ok(n) => buf = &buf[n..],
            Err(e)
                if e.kind() == std::io::ErrorKind::WouldBlock
                    || e.kind() == std::io::ErrorKind::Interrupted =>
            {
                std::thread::sleep(Duration::from_millis(1))
            }
            Err(_) => return,
        }
    }
}

fn pump_serial(core: &RelayCore, mut from: std::fs::File, mut to: std::fs::File, upstream: bool) {
    let mut buf = vec![0u8; 1024];
    while !core.stop.load(Ordering::Relaxed) {
        match from.read(&mut buf) {
            Ok(0) => std::thread::sleep(Duration::from_millis(2)),
            Ok(n) => {
                let chunk = &buf[..n];
                // A pulled cable: bytes sent while the link is down are lost.
                if core.faults.is_down(core.now_s()) {
                    if upstream {
                        core.stats.bytes_up.fetch_add(n as u64, Ordering::Relaxed);
                    }
                    continue;
                }
                let out = if upstream {
                    core.up(chunk)
                } else {
                    core.down(chunk);
                    chunk.to_vec()
                };
                let hold = core.hold(n);
                if !hold.is_zero() {
                    std::thread::sleep(hold);
                }
                write_all_nonblocking(&mut to, &out, core);
            }
            Err(e)
                if e.kind() == std::io::ErrorKind::WouldBlock
                    || e.kind() == std::io::ErrorKind::Interrupted =>
            {
                std::thread::sleep(Duration::from_millis(2))
            }
            // EIO while no process holds the other end open: wait for it to come back.
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

/// A 64-bit mix of `x` (SplitMix64): the byte-error burst's reproducible random stream.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

async fn pump_tcp(core: Arc<RelayCore>, inbound: TcpStream, outbound: TcpStream) {
    let opened_s = core.now_s();
    let (mut box_r, mut box_w) = inbound.into_split();
    let (mut host_r, mut host_w) = outbound.into_split();
    let c_up = core.clone();
    let up = async move {
        let mut buf = vec![0u8; 4096];
        loop {
            if c_up.stop.load(Ordering::Relaxed) || c_up.faults.is_down(c_up.now_s()) {
                return;
            }
            match tokio::time::timeout(Duration::from_millis(20), box_r.read(&mut buf)).await {
                Err(_) => continue,
                Ok(Ok(0)) | Ok(Err(_)) => return,
                Ok(Ok(n)) if c_up.faults.is_half_open(opened_s, c_up.now_s()) => {
                    // Half-open: the bytes vanish, the socket stays open.
                    c_up.stats.bytes_up.fetch_add(n as u64, Ordering::Relaxed);
                }
                Ok(Ok(n)) => {
                    let out = c_up.up(&buf[..n]);
                    let hold = c_up.hold(n);
                    if !hold.is_zero() {
                        tokio::time::sleep(hold).await;
                    }
                    if host_w.write_all(&out).await.is_err() {
                        return;
                    }
                }
            }
        }
    };
    let c_down = core.clone();
    let down = async move {
        let mut buf = vec![0u8; 4096];
        loop {
            if c_down.stop.load(Ordering::Relaxed) || c_down.faults.is_down(c_down.now_s()) {
                return;
            }
            match tokio::time::timeout(Duration::from_millis(20), host_r.read(&mut buf)).await {
                Err(_) => continue,
                Ok(Ok(0)) | Ok(Err(_)) => return,
                Ok(Ok(_)) if c_down.faults.is_half_open(opened_s, c_down.now_s()) => {}
                Ok(Ok(n)) => {
                    c_down.down(&buf[..n]);
                    if box_w.write_all(&buf[..n]).await.is_err() {
                        return;
                    }
                }
            }
        }
    };
    // Either direction ending (peer closed, link fault) tears the whole connection down.
    tokio::select! {
        _ = up => {}
        _ = down => {}
    }
    if core.faults.is_down(core.now_s()) {
        core.stats.drops.fetch_add(1, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::time::ScaledClock;

    #[tokio::test]
    async fn tcp_relay_forwards_both_ways_and_drops_during_an_outage() {
        let host = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let host_addr = host.local_addr().unwrap();
        let clock: SharedClock = Arc::new(ScaledClock::new(1_000_000, 1.0));
        let faults = LinkFaults {
            down_s: vec![[0.5, 100.0]],
            ..Default::default()
        };
        let relay = Relay::tcp(1, host_addr, faults, clock, 1_000_000, 1.0)
            .await
            .unwrap();
        let mut edge = TcpStream::connect(&relay.box_endpoint).await.unwrap();
        let (mut at_host, _) = host.accept().await.unwrap();
        edge.write_all(b"hello").await.unwrap();
        let mut buf = [0u8; 5];
        at_host.read_exact(&mut buf).await.unwrap();
        assert_eq!(&buf, b"hello");
        at_host.write_all(b"ack").await.unwrap();
        let mut b3 = [0u8; 3];
        edge.read_exact(&mut b3).await.unwrap();
        assert_eq!(&b3, b"ack");
        assert_eq!(relay.stats().bytes_up.load(Ordering::Relaxed), 5);
        // After 0.5 s the link goes down: the relay closes the connection.
        tokio::time::sleep(Duration::from_millis(700)).await;
        let n = tokio::time::timeout(Duration::from_secs(2), edge.read(&mut buf))
            .await
            .unwrap()
            .unwrap_or(0);
        assert_eq!(n, 0, "connection must be closed during the outage");
        relay.stop();
    }

    #[test]
    fn the_message_tap_sees_every_frame_decoded_before_corruption_and_counts_overflow() {
        let clock: SharedClock = Arc::new(ScaledClock::new(0, 1.0));
        let faults = LinkFaults {
            corrupt: vec![(0.0, 1000)],
            ..Default::default()
        };
        let core = RelayCore::new(5, faults, clock, 0, 1.0);
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        *core.tap.lock().unwrap() = Some(tx);
        let report = protocol::FrameReport {
            seq: 11,
            camera: CameraKind::Rgb,
            capture_time_us: 123,
            detections: Vec::new(),
            heat_spots: Vec::new(),
            mask: Default::default(),
            site_from_rig: None,
            appearance: Vec::new(),
        };
        let health = Message::Health(protocol::Health {
            time_us: 9,
            uptime_s: 1,
            sources: Vec::new(),
            stage_fps_centi: Vec::new(),
            queue_depth: 0,
            queue_dropped: 0,
            buffer_len: 0,
            buffer_capacity: 0,
            buffer_overflowed: 0,
            board_temp_centi_c: None,
            last_ack_times_us: None,
        });
        let mut wire = Vec::new();
        let messages = [Message::FrameReport(report), health.clone(), health];
        // Sealed as a box does; the box's key log gave the relay the session keys.
        let mut sealer = protocol::auth::Sealer::new([0x31; 32], 5);
        *core.keys.lock().unwrap() = Some(protocol::noise::TransportKeys {
            edge_to_host: [0x31; 32],
            host_to_edge: [0x32; 32],
        });
        for m in &messages {
            let payload = sealer.seal(m).unwrap();
            assert!(
                decode_payload(&payload, None).is_none(),
                "sealed: unreadable without the key"
            );
            encode_frame(&payload, &mut wire).unwrap();
        }
        // Byte by byte, as a slow serial link delivers them; the forwarded copy is corrupted.
        let mut forwarded = Vec::new();
        for b in &wire {
            forwarded.extend(core.up(std::slice::from_ref(b)));
        }
        assert_ne!(forwarded, wire, "the fault corrupted the forwarded bytes");
        let got: Vec<TappedMessage> = rx.try_iter().collect();
        assert_eq!(got.len(), 2, "the third did not fit the tap");
        assert_eq!(got[0].message, messages[0]);
        assert_eq!(got[0].header.counter, 1);
        assert_eq!(got[0].direction, Direction::Up);
        assert_eq!(got[0].box_id, 5);
        assert_eq!(got[1].message, messages[1]);
        assert_eq!(core.stats.messages_tapped.load(Ordering::Relaxed), 2);
        assert_eq!(core.stats.messages_tap_dropped.load(Ordering::Relaxed), 1);
        // Garbage is not a message.
        assert!(decode_payload(&[1, 16, 5], None).is_none());
    }

    #[test]
    fn serial_relay_moves_bytes_between_two_real_ptys_and_corrupts_on_schedule() {
        let clock: SharedClock = Arc::new(ScaledClock::new(0, 1.0));
        let faults = LinkFaults {
            corrupt: vec![(0.0, 3)],
            ..Default::default()
        };
        let relay = Relay::serial(4, faults, clock, 0, 1.0).unwrap();
        let open = |p: &str| {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .open(p)
                .unwrap()
        };
        let mut edge = open(&relay.box_endpoint);
        let host_path = relay.host_endpoint.clone().unwrap();
        let mut host = open(host_path.to_str().unwrap());
        let sent: Vec<u8> = (0..400u32).map(|i| (i % 251) as u8).collect();
        edge.write_all(&sent).unwrap();
        let mut got = vec![0u8; sent.len()];
        host.read_exact(&mut got).unwrap();
        let diff = sent.iter().zip(&got).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 3, "exactly the scheduled bytes are corrupted");
        host.write_all(b"down").unwrap();
        let mut b4 = [0u8; 4];
        edge.read_exact(&mut b4).unwrap();
        assert_eq!(&b4, b"down");
        relay.stop();
    }
}
