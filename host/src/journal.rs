//! The delivery journal: every new report is stored in SQLite (WAL, `synchronous=FULL`)
//! before it is acked, so an ack means "durably held" and a `kill -9` or a power loss of the
//! host loses no acked report. Acks are contiguous per device: a report lost on the link
//! keeps the ack below it until the box resends it; gaps the box declares gone for good
//! ([`protocol::Delivery::lowest_pending`]) are passed.
//!
//! One thread owns the journal's connection. Connection tasks hand it every report through a
//! bounded channel (they wait when it is full: backpressure onto the link, never a drop); it
//! dedups by (device, seq) against what is durable, commits in small batches and then
//! publishes the new ack points. Rows are keyed (site, device, seq), so a report is in the
//! journal at most once. Fusion does not wait for the disk: the connection tasks forward a
//! report to fusion as soon as [`Received`] says it is new (a commit's fsync can take tens of
//! milliseconds; fusion latency must not).

use crate::store::StoreError;
use protocol::{DeviceId, FrameReport};
use rusqlite::{params, Connection, OptionalExtension};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot, watch};

/// Most operations committed in one transaction.
const MAX_BATCH: usize = 512;
/// How long a batch waits for more operations after its first one.
const BATCH_WINDOW: Duration = Duration::from_millis(5);
/// Out-of-order seqs held per device above the ack point; beyond this the oldest gap is
/// given up (counted) so memory stays bounded even if a box never declares its gaps.
const MAX_HELD_ABOVE: usize = 1 << 16;
/// How often rows older than the retention are deleted.
const PRUNE_EVERY: Duration = Duration::from_secs(60);

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS acks (
  site TEXT NOT NULL, device INTEGER NOT NULL, last_seq INTEGER NOT NULL, updated_us INTEGER NOT NULL,
  PRIMARY KEY (site, device));
CREATE TABLE IF NOT EXISTS reports (
  site TEXT NOT NULL, device INTEGER NOT NULL, seq INTEGER NOT NULL,
  capture_time_us INTEGER NOT NULL, recv_time_us INTEGER NOT NULL, body BLOB NOT NULL,
  PRIMARY KEY (site, device, seq)) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS reports_by_recv ON reports (site, recv_time_us);
";

fn sql(what: &'static str) -> impl FnOnce(rusqlite::Error) -> StoreError {
    move |source| StoreError::Sql { what, source }
}

/// SQLite stores INTEGER as i64; seqs are u64. The bit pattern is kept (order is only
/// compared in Rust), so no seq is ever refused.
fn to_sql(v: u64) -> i64 {
    v as i64
}

fn from_sql(v: i64) -> u64 {
    v as u64
}

/// Which seqs of one device the host durably holds: everything up to `acked`, plus `above`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Contiguity {
    /// Every seq up to and including this one is held or declared gone.
    pub acked: Option<u64>,
    /// Seqs held above `acked` (after a gap).
    pub above: BTreeSet<u64>,
}

impl Contiguity {
    /// Whether `seq` is held (or declared gone).
    pub fn contains(&self, seq: u64) -> bool {
        self.acked.is_some_and(|a| seq <= a) || self.above.contains(&seq)
    }

    /// Records `seq` as held; returns false if it already was.
    pub fn insert(&mut self, seq: u64) -> bool {
        if self.contains(seq) {
            return false;
        }
        match self.acked {
            Some(a) if seq == a + 1 => self.acked = Some(seq),
            _ => {
                self.above.insert(seq);
            }
        }
        self.advance();
        true
    }

    /// The box says every seq below `lowest_pending` that is not held will never come.
    pub fn declare(&mut self, lowest_pending: u64) {
        let floor = lowest_pending.checked_sub(1);
        if floor > self.acked {
            self.acked = floor;
            self.above = self.above.split_off(&lowest_pending);
        }
        self.advance();
    }

    /// Gives up the oldest gap (memory bound); returns how many seqs were skipped.
    fn give_up_oldest_gap(&mut self) -> u64 {
        let Some(&first) = self.above.iter().next() else {
            return 0;
        };
        let skipped = first - self.acked.map_or(0, |a| a + 1);
        self.acked = Some(first.saturating_sub(1));
        self.advance();
        skipped
    }

    /// Moves the ack point over seqs held right above it. Without an ack point (the box has
    /// not declared where it starts) nothing is acked: the first seq that arrives is not
    /// proof that none below it is missing.
    fn advance(&mut self) {
        let Some(mut acked) = self.acked else { return };
        while let Some(&first) = self.above.iter().next() {
            if first > acked + 1 {
                break;
            }
            self.above.remove(&first);
            acked = acked.max(first);
        }
        self.acked = Some(acked);
    }
}

/// Delivery figures of one device (for snapshots and metrics).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DeviceDelivery {
    /// The durable, contiguous ack point.
    pub acked: Option<u64>,
    /// Seqs held above the ack point, waiting for a resend to fill the gap below them.
    pub held_above: usize,
    /// Reports received (new and duplicate) since the host started.
    pub received: u64,
    /// New reports stored since the host started.
    pub stored: u64,
    /// Reports received again although already held (resends after a lost ack or outage).
    pub duplicates: u64,
    /// Seqs given up because too many were held above a gap the box never filled.
    pub given_up: u64,
}

/// The seqs received per device (held in memory, committed or not): the connection tasks'
/// dedup for forwarding to fusion. Starts as what the journal holds.
#[derive(Debug, Default)]
pub struct Received(Mutex<BTreeMap<DeviceId, Contiguity>>);

impl Received {
    /// Records a received report; true if it was not received before (forward it).
    pub fn insert(&self, device: DeviceId, seq: u64) -> bool {
        let mut map = lock(&self.0);
        let c = map.entry(device).or_default();
        let new = c.insert(seq);
        if c.above.len() > MAX_HELD_ABOVE {
            c.give_up_oldest_gap();
        }
        new
    }

    /// The box declared every missing seq below `lowest_pending` gone.
    pub fn declare(&self, device: DeviceId, lowest_pending: u64) {
        lock(&self.0)
            .entry(device)
            .or_default()
            .declare(lowest_pending);
    }
}

/// What a connection task hands the journal.
#[derive(Debug)]
pub enum JournalOp {
    /// A report as received.
    Report {
        device: DeviceId,
        report: Box<FrameReport>,
        recv_time_us: u64,
    },
    /// The box's declaration of gaps (from [`protocol::Delivery`]).
    Declare {
        device: DeviceId,
        lowest_pending: u64,
    },
    /// Answered once everything before it is committed (tests, shutdown).
    Flush(oneshot::Sender<()>),
}

/// Settings of the journal.
#[derive(Debug, Clone)]
pub struct JournalOptions {
    /// Rows received longer ago than this are deleted.
    pub retention: Duration,
    /// Capacity of the channel from the connections.
    pub queue: usize,
}

impl Default for JournalOptions {
    fn default() -> Self {
        Self {
            retention: Duration::from_secs(7 * 24 * 3600),
            queue: 1024,
        }
    }
}

/// Handle to the journal thread. Dropping every clone of [`Journal::sender`] ends the thread
/// after a last commit; [`Journal::close`] waits for it.
#[derive(Debug)]
pub struct Journal {
    sender: mpsc::Sender<JournalOp>,
    acked: watch::Receiver<Arc<BTreeMap<DeviceId, u64>>>,
    stats: Arc<Mutex<BTreeMap<DeviceId, DeviceDelivery>>>,
    received: Arc<Received>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // Plain counters: a panic elsewhere cannot leave them inconsistent.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Journal {
    /// Opens the journal in the database at `path` (`None`: in memory, lost on exit) and
    /// starts its thread.
    pub fn open(
        path: Option<&Path>,
        site_id: &str,
        clock: protocol::time::SharedClock,
        options: JournalOptions,
    ) -> Result<Self, StoreError> {
        let conn = open_conn(path)?;
        let state = load_state(&conn, site_id)?;
        let acked: BTreeMap<DeviceId, u64> = state
            .iter()
            .filter_map(|(d, c)| c.acked.map(|a| (*d, a)))
            .collect();
        let stats: BTreeMap<DeviceId, DeviceDelivery> = state
            .iter()
            .map(|(d, c)| {
                (
                    *d,
                    DeviceDelivery {
                        acked: c.acked,
                        held_above: c.above.len(),
                        ..Default::default()
                    },
                )
            })
            .collect();
        let received = Arc::new(Received(Mutex::new(state.clone())));
        let (sender, receiver) = mpsc::channel(options.queue.max(1));
        let (acked_tx, acked_rx) = watch::channel(Arc::new(acked));
        let stats = Arc::new(Mutex::new(stats));
        let mut writer = Writer {
            conn,
            site: site_id.to_string(),
            state,
            stats: stats.clone(),
            acked_tx,
            clock,
            retention: options.retention,
            last_prune: Instant::now(),
        };
        let thread = std::thread::Builder::new()
            .name("host-journal".into())
            .spawn(move || writer.run(receiver))
            .map_err(|source| StoreError::Thread { source })?;
        Ok(Self {
            sender,
            acked: acked_rx,
            stats,
            received,
            thread: Some(thread),
        })
    }

    /// What has been received (the dedup for forwarding to fusion).
    pub fn received(&self) -> Arc<Received> {
        self.received.clone()
    }

    /// Where connection tasks send reports and declarations.
    pub fn sender(&self) -> mpsc::Sender<JournalOp> {
        self.sender.clone()
    }

    /// The durable ack point of every device, updated after each commit.
    pub fn acked(&self) -> watch::Receiver<Arc<BTreeMap<DeviceId, u64>>> {
        self.acked.clone()
    }

    /// The shared delivery figures.
    pub fn stats(&self) -> Arc<Mutex<BTreeMap<DeviceId, DeviceDelivery>>> {
        self.stats.clone()
    }

    /// Ends the thread after its last commit (every other sender must be gone, or it waits
    /// for them) and waits for it.
    pub fn close(mut self) {
        let (tx, rx) = oneshot::channel();
        if self.sender.try_send(JournalOp::Flush(tx)).is_ok() {
            let _ = rx.blocking_recv();
        }
        drop(self.sender);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn open_conn(path: Option<&Path>) -> Result<Connection, StoreError> {
    let conn = match path {
        Some(p) => Connection::open(p).map_err(|source| StoreError::Open {
            path: p.to_path_buf(),
            source,
        })?,
        None => Connection::open_in_memory().map_err(|source| StoreError::Open {
            path: PathBuf::from(":memory:"),
            source,
        })?,
    };
    conn.busy_timeout(Duration::from_secs(10))
        .map_err(sql("busy timeout"))?;
    // FULL: each commit is on the medium before its acks go out (a power loss of the site
    // office then loses no acked report either).
    conn.execute_batch("PRAGMA journal_mode=WAL; PRAGMA synchronous=FULL;")
        .map_err(sql("journal pragmas"))?;
    conn.execute_batch(SCHEMA).map_err(sql("journal schema"))?;
    Ok(conn)
}

/// The held seqs of every device: the ack point from `acks`, and every stored seq above it.
fn load_state(conn: &Connection, site: &str) -> Result<BTreeMap<DeviceId, Contiguity>, StoreError> {
    let mut state: BTreeMap<DeviceId, Contiguity> = BTreeMap::new();
    let mut stmt = conn
        .prepare("SELECT device, last_seq FROM acks WHERE site = ?1")
        .map_err(sql("read acks"))?;
    let rows = stmt
        .query_map(params![site], |r| {
            Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?))
        })
        .map_err(sql("read acks"))?;
    for row in rows {
        let (d, s) = row.map_err(sql("read acks"))?;
        if let Ok(d) = DeviceId::try_from(d) {
            state.entry(d).or_default().acked = Some(from_sql(s));
        }
    }
    let mut above = conn
        .prepare("SELECT device, seq FROM reports WHERE site = ?1 AND device = ?2 AND seq > ?3")
        .map_err(sql("read held reports"))?;
    for (device, c) in state.iter_mut() {
        let Some(acked) = c.acked else { continue };
        let rows = above
            .query_map(params![site, device, to_sql(acked)], |r| r.get::<_, i64>(1))
            .map_err(sql("read held reports"))?;
        for seq in rows {
            c.above
                .insert(from_sql(seq.map_err(sql("read held reports"))?));
        }
        c.advance();
    }
    Ok(state)
}

struct Writer {
    conn: Connection,
    site: String,
    state: BTreeMap<DeviceId, Contiguity>,
    stats: Arc<Mutex<BTreeMap<DeviceId, DeviceDelivery>>>,
    acked_tx: watch::Sender<Arc<BTreeMap<DeviceId, u64>>>,
    clock: protocol::time::SharedClock,
    retention: Duration,
    last_prune: Instant,
}

impl Writer {
    fn run(&mut self, mut receiver: mpsc::Receiver<JournalOp>) {
        while let Some(first) = receiver.blocking_recv() {
            let mut batch = vec![first];
            let started = Instant::now();
            while batch.len() < MAX_BATCH && started.elapsed() < BATCH_WINDOW {
                match receiver.try_recv() {
                    Ok(op) => batch.push(op),
                    Err(mpsc::error::TryRecvError::Empty) => {
                        std::thread::sleep(Duration::from_micros(500))
                    }
                    Err(mpsc::error::TryRecvError::Disconnected) => break,
                }
            }
            self.commit_batch(batch);
            if self.last_prune.elapsed() >= PRUNE_EVERY {
                self.last_prune = Instant::now();
                self.prune();
            }
        }
    }

    fn commit_batch(&mut self, batch: Vec<JournalOp>) {
        let before = self.state.clone();
        let mut flushes = Vec::new();
        let mut changed = false;
        let mut stat_delta: BTreeMap<DeviceId, DeviceDelivery> = BTreeMap::new();
        let result = (|| -> Result<(), StoreError> {
            let tx = self.conn.transaction().map_err(sql("journal begin"))?;
            {
                let mut insert = tx
                    .prepare_cached(
                        "INSERT OR IGNORE INTO reports (site, device, seq, capture_time_us, recv_time_us, body) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                    )
                    .map_err(sql("journal prepare"))?;
                for op in batch {
                    match op {
                        JournalOp::Report {
                            device,
                            report,
                            recv_time_us,
                        } => {
                            let d = stat_delta.entry(device).or_default();
                            d.received += 1;
                            let c = self.state.entry(device).or_default();
                            if c.contains(report.seq) {
                                d.duplicates += 1;
                                continue;
                            }
                            let body =
                                postcard::to_stdvec(&*report).map_err(|e| StoreError::Encode {
                                    what: "report",
                                    detail: e.to_string(),
                                })?;
                            insert
                                .execute(params![
                                    self.site,
                                    device,
                                    to_sql(report.seq),
                                    to_sql(report.capture_time_us),
                                    to_sql(recv_time_us),
                                    body
                                ])
                                .map_err(sql("journal insert"))?;
                            c.insert(report.seq);
                            if c.above.len() > MAX_HELD_ABOVE {
                                d.given_up += c.give_up_oldest_gap();
                            }
                            d.stored += 1;
                            changed = true;
                        }
                        JournalOp::Declare {
                            device,
                            lowest_pending,
                        } => {
                            let c = self.state.entry(device).or_default();
                            let old = c.acked;
                            c.declare(lowest_pending);
                            changed |= c.acked != old;
                        }
                        JournalOp::Flush(reply) => flushes.push(reply),
                    }
                }
                let now = self.clock.now_us();
                let mut ack = tx
                    .prepare_cached("INSERT INTO acks (site, device, last_seq, updated_us) VALUES (?1, ?2, ?3, ?4) ON CONFLICT(site, device) DO UPDATE SET last_seq = MAX(last_seq, excluded.last_seq), updated_us = excluded.updated_us")
                    .map_err(sql("journal prepare acks"))?;
                for (device, c) in &self.state {
                    if let Some(a) = c.acked {
                        if before.get(device).and_then(|b| b.acked) != Some(a) {
                            ack.execute(params![self.site, device, to_sql(a), to_sql(now)])
                                .map_err(sql("journal acks"))?;
                        }
                    }
                }
            }
            tx.commit().map_err(sql("journal commit"))
        })();
        match result {
            Ok(()) => {
                let mut stats = lock(&self.stats);
                for (device, delta) in stat_delta {
                    let s = stats.entry(device).or_default();
                    s.received += delta.received;
                    s.stored += delta.stored;
                    s.duplicates += delta.duplicates;
                    s.given_up += delta.given_up;
                }
                for (device, c) in &self.state {
                    let s = stats.entry(*device).or_default();
                    s.acked = c.acked;
                    s.held_above = c.above.len();
                }
                drop(stats);
                if changed {
                    let acked = self
                        .state
                        .iter()
                        .filter_map(|(d, c)| c.acked.map(|a| (*d, a)))
                        .collect();
                    self.acked_tx.send_replace(Arc::new(acked));
                }
            }
            Err(e) => {
                // Nothing of the batch is acked: the boxes keep and resend those reports.
                tracing::error!(error = %e, "journal commit failed; the batch stays unacked");
                self.state = before;
            }
        }
        for reply in flushes {
            let _ = reply.send(());
        }
    }

    fn prune(&mut self) {
        let cutoff = self
            .clock
            .now_us()
            .saturating_sub(self.retention.as_micros() as u64);
        if let Err(e) = self.conn.execute(
            "DELETE FROM reports WHERE site = ?1 AND recv_time_us < ?2",
            params![self.site, to_sql(cutoff)],
        ) {
            tracing::warn!(error = %e, "journal prune failed");
        }
    }
}

/// Reads the journal of `site` in `path` (tests, audits): every stored (device, seq) with
/// its report.
pub fn read_reports(path: &Path, site: &str) -> Result<Vec<(DeviceId, FrameReport)>, StoreError> {
    let conn = Connection::open(path).map_err(|source| StoreError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    conn.busy_timeout(Duration::from_secs(10))
        .map_err(sql("busy timeout"))?;
    let exists: Option<String> = conn
        .query_row(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name = 'reports'",
            [],
            |r| r.get(0),
        )
        .optional()
        .map_err(sql("journal lookup"))?;
    if exists.is_none() {
        return Ok(Vec::new());
    }
    let mut stmt = conn
        .prepare("SELECT device, body FROM reports WHERE site = ?1 ORDER BY device, seq")
        .map_err(sql("journal read"))?;
    let rows = stmt
        .query_map(params![site], |r| {
            Ok((r.get::<_, i64>(0)?, r.get::<_, Vec<u8>>(1)?))
        })
        .map_err(sql("journal read"))?;
    let mut out = Vec::new();
    for row in rows {
        let (d, body) = row.map_err(sql("journal read"))?;
        // Any protocol version this build reads: rows written before an upgrade (protocol 3,
        // no appearance) are kept for days.
        let (report, _) = FrameReport::take_from_bytes(&body).map_err(|e| StoreError::Encode {
            what: "stored report",
            detail: e.to_string(),
        })?;
        if let Ok(d) = DeviceId::try_from(d) {
            out.push((d, report));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn without_a_declaration_nothing_is_acked() {
        // The box's Delivery (and report 1) were lost on the line: report 2 must not be
        // taken as the start.
        let mut c = Contiguity::default();
        assert!(c.insert(2));
        assert_eq!(c.acked, None);
        c.declare(1);
        assert_eq!(c.acked, Some(0), "1 is still missing");
        assert!(c.insert(1));
        assert_eq!(c.acked, Some(2));
    }

    #[test]
    fn contiguity_waits_for_gaps_and_passes_declared_ones() {
        let mut c = Contiguity::default();
        c.declare(1);
        assert_eq!(c.acked, Some(0));
        assert!(c.insert(1));
        assert!(c.insert(3));
        assert_eq!(c.acked, Some(1), "2 is missing: the ack stays below it");
        assert!(!c.insert(3), "duplicate");
        assert!(c.insert(2));
        assert_eq!(c.acked, Some(3));
        // A restart skipped ahead: 4..=99 will never come.
        assert!(c.insert(100));
        assert_eq!(c.acked, Some(3));
        c.declare(100);
        assert_eq!(c.acked, Some(100));
        assert!(c.above.is_empty());
        // A stale declaration never moves the ack back.
        c.declare(5);
        assert_eq!(c.acked, Some(100));
    }

    proptest! {
        /// Any arrival order of a set of seqs, with declarations of the gaps below the
        /// lowest pending, ends with the ack at the highest seq and nothing held above.
        #[test]
        fn contiguity_converges(mut seqs in proptest::collection::btree_set(1u64..200, 1..60), shuffle in any::<u64>()) {
            let mut c = Contiguity::default();
            let lowest = *seqs.iter().next().unwrap_or(&1);
            // Reports may arrive before the declaration: nothing is acked until it comes.
            let early = (shuffle % 3) as usize;
            for s in seqs.iter().rev().take(early) {
                c.insert(*s);
                prop_assert_eq!(c.acked, None);
            }
            c.declare(lowest);
            let mut order: Vec<u64> = seqs.iter().copied().collect();
            let n = order.len();
            for i in 0..n {
                let j = ((shuffle.wrapping_mul(i as u64 + 7)) % n as u64) as usize;
                order.swap(i, j);
            }
            let max = *seqs.iter().last().unwrap_or(&1);
            for s in &order {
                if c.contains(*s) {
                    continue;
                }
                prop_assert!(c.insert(*s));
                prop_assert!(c.acked.is_some_and(|a| a >= lowest - 1));
                prop_assert!(c.acked.is_some_and(|a| a <= max));
            }
            // The box declares each remaining gap as it moves on.
            let gaps: Vec<u64> = (lowest..=max).filter(|s| !seqs.contains(s)).collect();
            for g in gaps {
                c.declare(g + 1);
                seqs.insert(g);
            }
            prop_assert_eq!(c.acked, Some(max));
            prop_assert!(c.above.is_empty());
        }
    }
}
