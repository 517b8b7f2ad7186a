//! The CO2 ledger: an append-only SQLite table of activity entries, idempotent by key.
//!
//! Each entry carries the site id, a source (`host`, `csv`, …), a key unique within
//! (site, source), the activity (UTC µs time, kind, item, quantity, unit, distance, transport
//! mode, segment and, for progress, who observed it),
//! the time it was recorded and, for a correction, the id of the entry it supersedes.
//! Recording the same key twice is a no-op, so replaying a recording or re-ingesting a CSV
//! gives the same totals. Entries are never updated or deleted: a correction is a new entry
//! that supersedes an earlier one (which then no longer counts); to correct a correction,
//! correct the newest entry of the chain. Emissions are computed at report time from the
//! stored activity with the config in force, so every total can be traced back to entries
//! ([`crate::report::trace`]).
//!
//! Progress entries are observations of a state (built quantity X_m so far), not flows: the
//! report takes the latest one per element at each period end ([`crate::design`]); they are
//! never summed.

use std::collections::HashMap;
use std::path::Path;

use rusqlite::{params, Connection, OptionalExtension};
use sha2::{Digest, Sha256};

use crate::activity::{Activity, ActivityKind, CsvRow};
use crate::design::{Progress, ProgressSource, ProgressValue};

/// Errors of the ledger.
#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    /// SQLite failed.
    #[error("ledger {context}: {source}")]
    Sqlite {
        /// What the ledger was doing.
        context: &'static str,
        /// The SQLite error.
        source: rusqlite::Error,
    },
    /// A correction names an entry that does not exist in this site.
    #[error("no entry {id} in site `{site_id}`")]
    UnknownEntry {
        /// Entry id.
        id: i64,
        /// Site id.
        site_id: String,
    },
    /// A correction names an entry that an earlier correction already superseded.
    #[error("entry {id} is already corrected by entry {by}; correct entry {by} instead")]
    AlreadyCorrected {
        /// Entry id.
        id: i64,
        /// The correcting entry.
        by: i64,
    },
    /// The file was made by an earlier schema (before the `uid` column).
    #[error(
        "ledger file has an older schema without the `uid` column; re-create it from its CSVs"
    )]
    OldSchema,
    /// A stored row has a kind this build does not know.
    #[error("entry {id}: unknown stored kind `{kind}`")]
    StoredKind {
        /// Entry id.
        id: i64,
        /// The stored text.
        kind: String,
    },
}

fn sql(context: &'static str) -> impl FnOnce(rusqlite::Error) -> LedgerError {
    move |source| LedgerError::Sqlite { context, source }
}

/// A live measurement from the host, recorded idempotently by `key`.
///
/// Record *increments* (worker-time or operating time accrued since the previous record),
/// not running totals, each under its own key, e.g. `labour/2026-12-13T10:00:00Z` for the
/// minute starting then, or `machinery/excavator/<track id>/<interval>`.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveActivity<'a> {
    /// Site id (the site file's `[site] id`).
    pub site_id: &'a str,
    /// Producer, e.g. `host`.
    pub source: &'a str,
    /// Idempotency key, unique within (site, source).
    pub key: &'a str,
    /// End of the measured interval, UTC µs.
    pub time_us: i64,
    /// What was measured.
    pub kind: LiveKind<'a>,
}

/// What a live record measured.
#[derive(Debug, Clone, PartialEq)]
pub enum LiveKind<'a> {
    /// Worker presence: sum over workers of seconds on site (Eq. 29 through the labour unit,
    /// e.g. 8 h × 3600 worker-seconds = 1 worker-day).
    Labour {
        /// Worker-seconds accrued.
        worker_seconds: f64,
    },
    /// Machine operating time of one kind (Eq. 30 through the kind's fuel rate).
    Machinery {
        /// Machine kind, as in `[[co2.machinery]] kind`.
        kind: &'a str,
        /// Operating seconds accrued.
        operating_seconds: f64,
    },
}

impl LiveActivity<'_> {
    /// The activity record this live measurement stands for.
    pub fn activity(&self) -> Activity {
        let (kind, item, quantity, unit) = match &self.kind {
            LiveKind::Labour { worker_seconds } => {
                (ActivityKind::Labour, "worker", *worker_seconds, "worker-s")
            }
            LiveKind::Machinery {
                kind,
                operating_seconds,
            } => (ActivityKind::Machinery, *kind, *operating_seconds, "s"),
        };
        Activity {
            time_us: self.time_us,
            kind,
            item: item.to_string(),
            quantity: Some(quantity),
            unit: unit.to_string(),
            distance_km: None,
            mode: None,
            segment: None,
            progress_source: None,
            sigma: None,
        }
    }
}

impl Progress {
    /// The activity record a progress observation is stored as (kind `progress`, the element
    /// in `segment`, a fraction as unit `fraction`).
    pub fn activity(&self) -> Activity {
        let (quantity, unit) = match &self.value {
            ProgressValue::Built { value, unit } => (*value, unit.clone()),
            ProgressValue::Fraction(f) => (*f, "fraction".to_string()),
        };
        Activity {
            time_us: self.time_us,
            kind: ActivityKind::Progress,
            item: String::new(),
            quantity: Some(quantity),
            unit,
            distance_km: None,
            mode: None,
            segment: Some(self.element.clone()),
            progress_source: Some(self.source),
            sigma: self.sigma,
        }
    }
}

/// One stored entry.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Entry {
    /// Row id, increasing in recording order.
    pub id: i64,
    /// Site id.
    pub site_id: String,
    /// Producer.
    pub source: String,
    /// Idempotency key.
    pub key: String,
    /// When it was recorded, UTC µs.
    pub recorded_us: i64,
    /// The entry this one corrects, if any.
    pub corrects: Option<i64>,
    /// The activity.
    pub activity: Activity,
}

/// Outcome of a batch ingest.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct IngestSummary {
    /// New entries written.
    pub inserted: u64,
    /// Records whose key was already in the ledger (not counted again).
    pub duplicates: u64,
}

/// The SQLite-backed ledger (one connection; wrap in a `Mutex` to share across threads).
#[derive(Debug)]
pub struct Ledger {
    conn: Connection,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS entries (
    id          INTEGER PRIMARY KEY,
    site_id     TEXT    NOT NULL,
    source      TEXT    NOT NULL,
    key         TEXT    NOT NULL,
    time_us     INTEGER NOT NULL,
    kind        TEXT    NOT NULL,
    item        TEXT    NOT NULL,
    quantity    REAL,
    unit        TEXT    NOT NULL,
    distance_km REAL,
    segment     TEXT,
    corrects    INTEGER REFERENCES entries(id),
    mode        TEXT,
    progress_source TEXT,
    sigma       REAL,
    recorded_us INTEGER NOT NULL,
    -- SHA-256(site_id, source, key) truncated to 128 bits: a compact unique index that makes
    -- (site, source, key) idempotent at a million rows.
    uid         BLOB    NOT NULL UNIQUE
);
CREATE INDEX IF NOT EXISTS entries_corrects ON entries(corrects) WHERE corrects IS NOT NULL;
";

const INSERT: &str = "INSERT OR IGNORE INTO entries
    (site_id, source, key, time_us, kind, item, quantity, unit, distance_km, segment, corrects, recorded_us, uid, mode, progress_source, sigma)
    VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16)";

const SELECT_COLUMNS: &str =
    "e.id, e.site_id, e.source, e.key, e.time_us, e.kind, e.item, e.quantity, e.unit, e.distance_km, e.segment, e.corrects, e.recorded_us, e.mode, e.progress_source, e.sigma";

fn now_us() -> i64 {
    chrono::Utc::now().timestamp_micros()
}

/// Content key of a CSV record: SHA-256 of its normalised fields, plus the occurrence
/// number of identical records in the same batch (two identical deliveries in one file are
/// two entries; the same file twice is still two entries).
pub fn content_key(activity: &Activity, occurrence: u32) -> String {
    let mut key = String::with_capacity(44);
    push_key(&mut key, &content_digest(activity), occurrence);
    key
}

/// The first 128 bits of SHA-256 over an activity's normalised fields: the content key
/// without its text form (the bulk path hashes each row once and formats the key only when
/// binding it).
fn content_digest(activity: &Activity) -> [u8; 16] {
    let mut h = Sha256::new();
    h.update(activity.time_us.to_le_bytes());
    h.update(activity.kind.name().as_bytes());
    h.update([0]);
    update_lowercase(&mut h, &activity.item);
    h.update([0]);
    h.update(
        activity
            .quantity
            .map(f64::to_bits)
            .unwrap_or(u64::MAX)
            .to_le_bytes(),
    );
    h.update(activity.unit.as_bytes());
    h.update([0]);
    h.update(
        activity
            .distance_km
            .map(f64::to_bits)
            .unwrap_or(u64::MAX)
            .to_le_bytes(),
    );
    h.update(activity.segment.as_deref().unwrap_or("").as_bytes());
    // Added with transport modes and progress sources: hashed only when present (and the
    // source only when not the CSV default), so keys of rows without them are unchanged.
    if let Some(mode) = &activity.mode {
        h.update(b"\0mode\0");
        update_lowercase(&mut h, mode);
    }
    if let Some(src) = activity
        .progress_source
        .filter(|s| *s != ProgressSource::Activity)
    {
        h.update(b"\0progress_source\0");
        h.update(src.name().as_bytes());
    }
    if let Some(sigma) = activity.sigma {
        h.update(b"\0sigma\0");
        h.update(sigma.to_bits().to_le_bytes());
    }
    let digest = h.finalize();
    let mut out = [0u8; 16];
    out.copy_from_slice(&digest[..16]);
    out
}

/// Feeds `text.to_lowercase()` to the hasher; ASCII (every catalogue item) goes through a
/// stack buffer instead of a new `String` per row (same bytes: ASCII lowercasing is what
/// `to_lowercase` does to ASCII).
fn update_lowercase(h: &mut Sha256, text: &str) {
    if text.is_ascii() {
        let mut buf = [0u8; 64];
        for chunk in text.as_bytes().chunks(buf.len()) {
            let lower = &mut buf[..chunk.len()];
            lower.copy_from_slice(chunk);
            lower.make_ascii_lowercase();
            h.update(&*lower);
        }
    } else {
        h.update(text.to_lowercase().as_bytes());
    }
}

/// Appends the text form of a content key: 32 hex digits, then `#<occurrence>` if > 0.
fn push_key(key: &mut String, digest: &[u8; 16], occurrence: u32) {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    let mut hex = [0u8; 32];
    for (pair, b) in hex.chunks_exact_mut(2).zip(digest) {
        pair[0] = HEX[usize::from(b >> 4)];
        pair[1] = HEX[usize::from(b & 0x0f)];
    }
    // Only ASCII hex digits were written, so this is always valid UTF-8.
    key.push_str(std::str::from_utf8(&hex).unwrap_or_default());
    if occurrence > 0 {
        use std::fmt::Write as _;
        // Writing to a String cannot fail.
        let _ = write!(key, "#{occurrence}");
    }
}

impl Ledger {
    /// Opens (creating if needed) a ledger file.
    pub fn open(path: impl AsRef<Path>) -> Result<Ledger, LedgerError> {
        let conn = Connection::open(path).map_err(sql("open"))?;
        conn.pragma_update(None, "journal_mode", "WAL")
            .map_err(sql("set WAL"))?;
        conn.pragma_update(None, "synchronous", "NORMAL")
            .map_err(sql("set synchronous"))?;
        Self::init(conn)
    }

    /// A ledger that lives in memory only (tests, one-shot reports).
    pub fn open_in_memory() -> Result<Ledger, LedgerError> {
        Self::init(Connection::open_in_memory().map_err(sql("open in memory"))?)
    }

    fn init(conn: Connection) -> Result<Ledger, LedgerError> {
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(sql("busy timeout"))?;
        // A page cache of up to 512 MiB (allocated only as used) keeps the (site, source, key) index in memory for
        // million-row ingests; it costs nothing for small ledgers.
        conn.pragma_update(None, "cache_size", -524_288)
            .map_err(sql("set cache size"))?;
        conn.execute_batch(SCHEMA).map_err(sql("create schema"))?;
        if conn.prepare("SELECT uid FROM entries LIMIT 0").is_err() {
            return Err(LedgerError::OldSchema);
        }
        // Files made before transport modes and progress sources: add the two columns
        // (NULL in old rows, which is what those rows meant).
        if conn.prepare("SELECT mode FROM entries LIMIT 0").is_err() {
            conn.execute_batch(
                "ALTER TABLE entries ADD COLUMN mode TEXT;
                 ALTER TABLE entries ADD COLUMN progress_source TEXT;",
            )
            .map_err(sql("add mode and progress_source columns"))?;
        }
        // Files made before camera σ was kept: add the column (NULL: no σ known).
        if conn.prepare("SELECT sigma FROM entries LIMIT 0").is_err() {
            conn.execute_batch("ALTER TABLE entries ADD COLUMN sigma REAL;")
                .map_err(sql("add sigma column"))?;
        }
        Ok(Ledger { conn })
    }

    /// Records one live measurement; `Ok(false)` if its key was already recorded.
    pub fn record_live(&self, live: &LiveActivity<'_>) -> Result<bool, LedgerError> {
        self.record(live.site_id, live.source, live.key, &live.activity())
    }

    /// Records one progress observation (a state: the latest per element counts) under
    /// (site, source, key); `Ok(false)` if already recorded.
    pub fn record_progress(
        &self,
        site_id: &str,
        source: &str,
        key: &str,
        progress: &Progress,
    ) -> Result<bool, LedgerError> {
        self.record(site_id, source, key, &progress.activity())
    }

    /// Records one activity under (site, source, key); `Ok(false)` if already recorded.
    pub fn record(
        &self,
        site_id: &str,
        source: &str,
        key: &str,
        activity: &Activity,
    ) -> Result<bool, LedgerError> {
        let mut stmt = self
            .conn
            .prepare_cached(INSERT)
            .map_err(sql("prepare insert"))?;
        let n = insert(&mut stmt, site_id, source, key, activity, None, now_us())?;
        Ok(n == 1)
    }

    /// Records CSV rows under source `csv` with content keys ([`content_key`]), in one
    /// transaction.
    pub fn ingest_csv_rows(
        &mut self,
        site_id: &str,
        rows: &[CsvRow],
    ) -> Result<IngestSummary, LedgerError> {
        self.ingest_activities(site_id, "csv", rows.iter().map(|r| &r.activity))
    }

    /// Records activities under `source` with content keys, in one transaction.
    ///
    /// Same keys, uids and dedup as recording each activity with [`content_key`] through
    /// [`Ledger::record`], but built for a million rows: one content digest per row, no
    /// per-row `String`s (item, unit and segment texts are interned, keys are formatted into
    /// one reused buffer at bind time), and rows inserted in uid order from a compact
    /// array, so both the unique index and the reads stay sequential.
    pub fn ingest_activities<'a>(
        &mut self,
        site_id: &str,
        source: &str,
        activities: impl IntoIterator<Item = &'a Activity>,
    ) -> Result<IngestSummary, LedgerError> {
        let activities: Vec<&Activity> = activities.into_iter().collect();
        let uid_prefix = uid_prefix(site_id, source);
        // The two SHA-256 per row (content digest, uid) are independent across rows: spread
        // them over the cores; dedup and interning stay sequential (batch order matters).
        let hashed = hash_rows(&activities, &uid_prefix);
        let mut texts = Interner::default();
        let mut seen: HashMap<u128, u32, DigestHash> =
            HashMap::with_capacity_and_hasher(activities.len(), DigestHash);
        let mut key = String::with_capacity(44);
        let mut batch: Vec<Pending> = Vec::with_capacity(activities.len());
        for (activity, (digest, first_uid)) in activities.iter().zip(hashed) {
            let count = seen.entry(u128::from_be_bytes(digest)).or_insert(0);
            let occurrence = *count;
            *count += 1;
            let uid = if occurrence == 0 {
                first_uid
            } else {
                key.clear();
                push_key(&mut key, &digest, occurrence);
                uid_with_prefix(&uid_prefix, &key)
            };
            batch.push(Pending {
                uid: u128::from_be_bytes(uid),
                digest,
                occurrence,
                time_us: activity.time_us,
                quantity: activity.quantity,
                distance_km: activity.distance_km,
                kind: activity.kind,
                item: texts.id(&activity.item),
                unit: texts.id(&activity.unit),
                segment: activity.segment.as_deref().map(|s| texts.id(s)),
                mode: activity.mode.as_deref().map(|s| texts.id(s)),
                progress_source: activity.progress_source,
                sigma: activity.sigma,
            });
        }
        drop(seen);
        // Insert in uid order: the unique index then fills almost sequentially instead of at
        // random pages (3-4x faster at a million rows). Row ids follow uid order within one
        // batch; time order lives in `time_us`. (Big-endian u128 order = BLOB byte order.)
        batch.sort_unstable_by_key(|p| p.uid);
        let tx = self.conn.transaction().map_err(sql("begin"))?;
        let mut inserted = 0usize;
        {
            let mut many = tx
                .prepare_cached(&bulk_insert_sql(ROWS_PER_INSERT))
                .map_err(sql("prepare bulk insert"))?;
            let mut one = tx
                .prepare_cached(&bulk_insert_sql(1))
                .map_err(sql("prepare insert"))?;
            let bulk = BulkRows {
                site_id,
                source,
                recorded_us: now_us(),
                texts: &texts,
            };
            let mut chunks = batch.chunks_exact(ROWS_PER_INSERT);
            for chunk in &mut chunks {
                inserted += bulk.insert(&mut many, chunk, &mut key)?;
            }
            for row in chunks.remainder().chunks(1) {
                inserted += bulk.insert(&mut one, row, &mut key)?;
            }
        }
        let summary = IngestSummary {
            inserted: inserted as u64,
            duplicates: (batch.len() - inserted) as u64,
        };
        tx.commit().map_err(sql("commit"))?;
        Ok(summary)
    }

    /// Appends a correction: a new entry that supersedes entry `id` of `site_id`. Returns the
    /// new entry's id, or `None` if the key was already recorded.
    pub fn correct(
        &self,
        site_id: &str,
        id: i64,
        source: &str,
        key: &str,
        activity: &Activity,
    ) -> Result<Option<i64>, LedgerError> {
        let exists: Option<String> = self
            .conn
            .query_row("SELECT site_id FROM entries WHERE id = ?1", [id], |r| {
                r.get(0)
            })
            .optional()
            .map_err(sql("find corrected entry"))?;
        if exists.as_deref() != Some(site_id) {
            return Err(LedgerError::UnknownEntry {
                id,
                site_id: site_id.to_string(),
            });
        }
        let by: Option<i64> = self
            .conn
            .query_row("SELECT id FROM entries WHERE corrects = ?1", [id], |r| {
                r.get(0)
            })
            .optional()
            .map_err(sql("find earlier correction"))?;
        if let Some(by) = by {
            let same_key: Option<i64> = self
                .conn
                .query_row(
                    "SELECT id FROM entries WHERE uid = ?1",
                    params![&uid(site_id, source, key)[..]],
                    |r| r.get(0),
                )
                .optional()
                .map_err(sql("find correction key"))?;
            if same_key == Some(by) {
                return Ok(None);
            }
            return Err(LedgerError::AlreadyCorrected { id, by });
        }
        let mut stmt = self
            .conn
            .prepare_cached(INSERT)
            .map_err(sql("prepare insert"))?;
        let n = insert(
            &mut stmt,
            site_id,
            source,
            key,
            activity,
            Some(id),
            now_us(),
        )?;
        Ok((n == 1).then(|| self.conn.last_insert_rowid()))
    }

    /// Calls `f` for every entry of `site_id` that counts (not superseded by a correction),
    /// in id order.
    pub fn for_each_effective(
        &self,
        site_id: &str,
        mut f: impl FnMut(Entry) -> Result<(), LedgerError>,
    ) -> Result<(), LedgerError> {
        let query = format!(
            "SELECT {SELECT_COLUMNS} FROM entries e WHERE e.site_id = ?1
             AND NOT EXISTS (SELECT 1 FROM entries c WHERE c.corrects = e.id) ORDER BY e.id"
        );
        let mut stmt = self
            .conn
            .prepare_cached(&query)
            .map_err(sql("prepare select"))?;
        let mut rows = stmt.query([site_id]).map_err(sql("select"))?;
        while let Some(row) = rows.next().map_err(sql("read row"))? {
            f(entry_from_row(row)?)?;
        }
        Ok(())
    }

    /// Calls `f(id, activity)` for every entry of `site_id` that counts, in id order — the
    /// report's hot path (superseded ids are collected first, then one table scan).
    pub fn for_each_effective_activity(
        &self,
        site_id: &str,
        mut f: impl FnMut(i64, Activity) -> Result<(), LedgerError>,
    ) -> Result<(), LedgerError> {
        let mut superseded = std::collections::HashSet::new();
        {
            let mut stmt = self
                .conn
                .prepare_cached(
                    "SELECT corrects FROM entries WHERE site_id = ?1 AND corrects IS NOT NULL",
                )
                .map_err(sql("prepare corrections"))?;
            let mut rows = stmt.query([site_id]).map_err(sql("select corrections"))?;
            while let Some(row) = rows.next().map_err(sql("read correction"))? {
                superseded.insert(row.get::<_, i64>(0).map_err(sql("read correction"))?);
            }
        }
        let mut stmt = self
            .conn
            .prepare_cached(
                // `+site_id`: a plain table scan in rowid order, not an index walk plus sort.
                "SELECT id, time_us, kind, item, quantity, unit, distance_km, segment, mode,
                 progress_source, sigma FROM entries WHERE +site_id = ?1 ORDER BY id",
            )
            .map_err(sql("prepare select"))?;
        let mut rows = stmt.query([site_id]).map_err(sql("select"))?;
        while let Some(row) = rows.next().map_err(sql("read row"))? {
            let get = |e| LedgerError::Sqlite {
                context: "read column",
                source: e,
            };
            let id: i64 = row.get(0).map_err(get)?;
            if superseded.contains(&id) {
                continue;
            }
            let kind_ref = row.get_ref(2).map_err(get)?;
            let kind_text = kind_ref.as_str().map_err(|e| get(e.into()))?;
            let kind = ActivityKind::parse(kind_text).ok_or_else(|| LedgerError::StoredKind {
                id,
                kind: kind_text.to_string(),
            })?;
            let activity = Activity {
                time_us: row.get(1).map_err(get)?,
                kind,
                item: row.get(3).map_err(get)?,
                quantity: row.get(4).map_err(get)?,
                unit: row.get(5).map_err(get)?,
                distance_km: row.get(6).map_err(get)?,
                mode: row.get(8).map_err(get)?,
                segment: row.get(7).map_err(get)?,
                progress_source: stored_source(id, row.get(9).map_err(get)?)?,
                sigma: row.get(10).map_err(get)?,
            };
            f(id, activity)?;
        }
        Ok(())
    }

    /// Every entry of `site_id`, superseded ones included, in id order (the audit trail).
    pub fn entries(&self, site_id: &str) -> Result<Vec<Entry>, LedgerError> {
        let query =
            format!("SELECT {SELECT_COLUMNS} FROM entries e WHERE e.site_id = ?1 ORDER BY e.id");
        let mut stmt = self
            .conn
            .prepare_cached(&query)
            .map_err(sql("prepare select"))?;
        let mut rows = stmt.query([site_id]).map_err(sql("select"))?;
        let mut out = Vec::new();
        while let Some(row) = rows.next().map_err(sql("read row"))? {
            out.push(entry_from_row(row)?);
        }
        Ok(out)
    }

    /// One entry of `site_id` by id.
    pub fn entry(&self, site_id: &str, id: i64) -> Result<Option<Entry>, LedgerError> {
        let query =
            format!("SELECT {SELECT_COLUMNS} FROM entries e WHERE e.site_id = ?1 AND e.id = ?2");
        let mut stmt = self
            .conn
            .prepare_cached(&query)
            .map_err(sql("prepare select"))?;
        let mut rows = stmt.query(params![site_id, id]).map_err(sql("select"))?;
        match rows.next().map_err(sql("read row"))? {
            Some(row) => Ok(Some(entry_from_row(row)?)),
            None => Ok(None),
        }
    }

    /// Number of entries of `site_id` (superseded ones included).
    pub fn count(&self, site_id: &str) -> Result<u64, LedgerError> {
        self.conn
            .query_row(
                "SELECT COUNT(*) FROM entries WHERE site_id = ?1",
                [site_id],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n.max(0) as u64)
            .map_err(sql("count"))
    }
}

/// The unique id of (site, source, key): SHA-256 over the three, length-prefixed, 16 bytes.
fn uid(site_id: &str, source: &str, key: &str) -> [u8; 16] {
    uid_with_prefix(&uid_prefix(site_id, source), key)
}

/// The uid hasher fed with (site, source), to be cloned per key of a batch.
fn uid_prefix(site_id: &str, source: &str) -> Sha256 {
    let mut h = Sha256::new();
    for part in [site_id, source] {
        h.update((part.len() as u64).to_le_bytes());
        h.update(part.as_bytes());
    }
    h
}

fn uid_with_prefix(prefix: &Sha256, key: &str) -> [u8; 16] {
    let mut h = prefix.clone();
    h.update((key.len() as u64).to_le_bytes());
    h.update(key.as_bytes());
    let digest = h.finalize();
    let mut out = [0u8; 16];
    out.copy_from_slice(&digest[..16]);
    out
}

/// Below this many rows a bulk ingest hashes on the calling thread only.
const PARALLEL_HASH_MIN_ROWS: usize = 20_000;

/// (content digest, uid of occurrence 0) of every row, in order; on up to 4 threads for
/// large batches.
fn hash_rows(activities: &[&Activity], uid_prefix: &Sha256) -> Vec<([u8; 16], [u8; 16])> {
    let hash_chunk = |chunk: &[&Activity]| -> Vec<([u8; 16], [u8; 16])> {
        let mut key = String::with_capacity(44);
        chunk
            .iter()
            .map(|activity| {
                let digest = content_digest(activity);
                key.clear();
                push_key(&mut key, &digest, 0);
                (digest, uid_with_prefix(uid_prefix, &key))
            })
            .collect()
    };
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(4);
    if threads < 2 || activities.len() < PARALLEL_HASH_MIN_ROWS {
        return hash_chunk(activities);
    }
    let chunk_len = activities.len().div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = activities
            .chunks(chunk_len)
            .map(|chunk| scope.spawn(move || hash_chunk(chunk)))
            .collect();
        let mut out = Vec::with_capacity(activities.len());
        for handle in handles {
            match handle.join() {
                Ok(part) => out.extend(part),
                // Hashing does not panic; if it ever did, keep the panic.
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
        out
    })
}

/// Rows per multi-row `INSERT` of a bulk ingest: 64 × 11 + 3 = 707 parameters, under the
/// 999 of the most restrictive SQLite builds; per-statement overhead drops ~64-fold.
const ROWS_PER_INSERT: usize = 64;

/// Parameters per row of [`bulk_insert_sql`] (site, source and recorded time are shared).
const PARAMS_PER_ROW: usize = 12;

/// `INSERT OR IGNORE` of `rows` rows: ?1 site, ?2 source, ?3 recorded_us shared by all
/// rows; then per row key, time_us, kind, item, quantity, unit, distance_km, segment, uid,
/// mode, progress_source, sigma.
fn bulk_insert_sql(rows: usize) -> String {
    let mut sql = String::from(
        "INSERT OR IGNORE INTO entries
        (site_id, source, key, time_us, kind, item, quantity, unit, distance_km, segment, corrects, recorded_us, uid, mode, progress_source, sigma)
        VALUES ",
    );
    for row in 0..rows {
        let b = 4 + row * PARAMS_PER_ROW;
        if row > 0 {
            sql.push(',');
        }
        sql.push_str(&format!(
            "(?1, ?2, ?{}, ?{}, ?{}, ?{}, ?{}, ?{}, ?{}, ?{}, NULL, ?3, ?{}, ?{}, ?{}, ?{})",
            b,
            b + 1,
            b + 2,
            b + 3,
            b + 4,
            b + 5,
            b + 6,
            b + 7,
            b + 8,
            b + 9,
            b + 10,
            b + 11
        ));
    }
    sql
}

/// What every row of one bulk ingest shares.
struct BulkRows<'t, 'a> {
    site_id: &'t str,
    source: &'t str,
    recorded_us: i64,
    texts: &'t Interner<'a>,
}

impl BulkRows<'_, '_> {
    /// Binds `rows` into a statement made by `bulk_insert_sql(rows.len())` and runs it;
    /// returns how many rows were new. `key` is a scratch buffer.
    fn insert(
        &self,
        stmt: &mut rusqlite::CachedStatement<'_>,
        rows: &[Pending],
        key: &mut String,
    ) -> Result<usize, LedgerError> {
        let bind = sql("bind insert");
        let mut run = || -> Result<usize, rusqlite::Error> {
            stmt.raw_bind_parameter(1, self.site_id)?;
            stmt.raw_bind_parameter(2, self.source)?;
            stmt.raw_bind_parameter(3, self.recorded_us)?;
            for (row, p) in rows.iter().enumerate() {
                let b = 4 + row * PARAMS_PER_ROW;
                key.clear();
                push_key(key, &p.digest, p.occurrence);
                stmt.raw_bind_parameter(b, key.as_str())?;
                stmt.raw_bind_parameter(b + 1, p.time_us)?;
                stmt.raw_bind_parameter(b + 2, p.kind.name())?;
                stmt.raw_bind_parameter(b + 3, self.texts.text(p.item))?;
                stmt.raw_bind_parameter(b + 4, p.quantity)?;
                stmt.raw_bind_parameter(b + 5, self.texts.text(p.unit))?;
                stmt.raw_bind_parameter(b + 6, p.distance_km)?;
                stmt.raw_bind_parameter(b + 7, p.segment.map(|s| self.texts.text(s)))?;
                stmt.raw_bind_parameter(b + 8, &p.uid.to_be_bytes()[..])?;
                stmt.raw_bind_parameter(b + 9, p.mode.map(|s| self.texts.text(s)))?;
                stmt.raw_bind_parameter(b + 10, p.progress_source.map(ProgressSource::name))?;
                stmt.raw_bind_parameter(b + 11, p.sigma)?;
            }
            stmt.raw_execute()
        };
        run().map_err(bind)
    }
}

/// One row of a bulk ingest, compact and self-contained so the uid-ordered insert loop
/// reads memory sequentially instead of chasing each `Activity`'s heap strings.
struct Pending {
    /// The 16 uid bytes as a big-endian integer (sorts like the BLOB).
    uid: u128,
    /// Content digest; the key is its hex form plus `#occurrence`.
    digest: [u8; 16],
    occurrence: u32,
    time_us: i64,
    quantity: Option<f64>,
    distance_km: Option<f64>,
    kind: ActivityKind,
    /// Interned texts ([`Interner`]).
    item: u32,
    unit: u32,
    segment: Option<u32>,
    mode: Option<u32>,
    progress_source: Option<ProgressSource>,
    sigma: Option<f64>,
}

/// Distinct texts of a batch (items, units, segments repeat across rows), by id.
#[derive(Default)]
struct Interner<'a> {
    ids: HashMap<&'a str, u32, DigestHash>,
    texts: Vec<&'a str>,
}

impl<'a> Interner<'a> {
    fn id(&mut self, text: &'a str) -> u32 {
        if let Some(&id) = self.ids.get(text) {
            return id;
        }
        let id = self.texts.len() as u32;
        self.texts.push(text);
        self.ids.insert(text, id);
        id
    }

    fn text(&self, id: u32) -> &'a str {
        self.texts.get(id as usize).copied().unwrap_or("")
    }
}

/// Hashes a 128-bit digest by folding it (it is already uniformly distributed; SipHash
/// over it would only cost time), and the short texts of [`Interner`] with FNV-1a (no
/// adversary: the keys come from the caller's own batch).
#[derive(Clone, Copy, Default)]
struct DigestHash;

impl std::hash::BuildHasher for DigestHash {
    type Hasher = DigestHasher;
    fn build_hasher(&self) -> DigestHasher {
        DigestHasher(0)
    }
}

/// The [`DigestHash`] hasher: `u128` keys fold their halves; other input is FNV-1a.
struct DigestHasher(u64);

impl std::hash::Hasher for DigestHasher {
    fn write(&mut self, bytes: &[u8]) {
        let mut h = self.0 ^ 0xcbf2_9ce4_8422_2325;
        for &b in bytes {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        self.0 = h;
    }

    fn write_u128(&mut self, value: u128) {
        self.0 ^= (value as u64) ^ ((value >> 64) as u64);
    }

    fn finish(&self) -> u64 {
        self.0
    }
}

fn insert(
    stmt: &mut rusqlite::CachedStatement<'_>,
    site_id: &str,
    source: &str,
    key: &str,
    a: &Activity,
    corrects: Option<i64>,
    recorded_us: i64,
) -> Result<usize, LedgerError> {
    let uid = uid(site_id, source, key);
    insert_with_uid(stmt, &uid, site_id, source, key, a, corrects, recorded_us)
}

#[allow(clippy::too_many_arguments)] // one column each; a struct would only rename them
fn insert_with_uid(
    stmt: &mut rusqlite::CachedStatement<'_>,
    uid: &[u8; 16],
    site_id: &str,
    source: &str,
    key: &str,
    a: &Activity,
    corrects: Option<i64>,
    recorded_us: i64,
) -> Result<usize, LedgerError> {
    stmt.execute(params![
        site_id,
        source,
        key,
        a.time_us,
        a.kind.name(),
        a.item,
        a.quantity,
        a.unit,
        a.distance_km,
        a.segment,
        corrects,
        recorded_us,
        &uid[..],
        a.mode,
        a.progress_source.map(ProgressSource::name),
        a.sigma
    ])
    .map_err(sql("insert"))
}

fn entry_from_row(row: &rusqlite::Row<'_>) -> Result<Entry, LedgerError> {
    let get = |e| LedgerError::Sqlite {
        context: "read column",
        source: e,
    };
    let id: i64 = row.get(0).map_err(get)?;
    let kind_text: String = row.get(5).map_err(get)?;
    let kind = ActivityKind::parse(&kind_text).ok_or(LedgerError::StoredKind {
        id,
        kind: kind_text,
    })?;
    Ok(Entry {
        id,
        site_id: row.get(1).map_err(get)?,
        source: row.get(2).map_err(get)?,
        key: row.get(3).map_err(get)?,
        corrects: row.get(11).map_err(get)?,
        recorded_us: row.get(12).map_err(get)?,
        activity: Activity {
            time_us: row.get(4).map_err(get)?,
            kind,
            item: row.get(6).map_err(get)?,
            quantity: row.get(7).map_err(get)?,
            unit: row.get(8).map_err(get)?,
            distance_km: row.get(9).map_err(get)?,
            mode: row.get(13).map_err(get)?,
            segment: row.get(10).map_err(get)?,
            progress_source: stored_source(id, row.get(14).map_err(get)?)?,
            sigma: row.get(15).map_err(get)?,
        },
    })
}

/// A stored progress source (`activity`, `cameras` or NULL).
fn stored_source(id: i64, text: Option<String>) -> Result<Option<ProgressSource>, LedgerError> {
    match text {
        None => Ok(None),
        Some(t) => ProgressSource::parse(&t)
            .map(Some)
            .ok_or(LedgerError::StoredKind { id, kind: t }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn live(key: &str, worker_seconds: f64) -> LiveActivity<'_> {
        LiveActivity {
            site_id: "s1",
            source: "host",
            key,
            time_us: 1_000,
            kind: LiveKind::Labour { worker_seconds },
        }
    }

    /// Content keys are stored in ledger files, so their definition must never drift: these
    /// were computed independently with Python's hashlib over the documented byte layout
    /// (time_us LE, kind NUL, lowercased item NUL, quantity bits LE or all-ones, unit NUL,
    /// distance bits LE or all-ones, segment; first 16 bytes in hex, `#n` for n > 0).
    #[test]
    fn content_keys_keep_their_definition() {
        let activity = |time_us,
                        kind,
                        item: &str,
                        quantity,
                        unit: &str,
                        distance_km,
                        segment: Option<&str>| Activity {
            time_us,
            kind,
            item: item.to_string(),
            quantity,
            unit: unit.to_string(),
            distance_km,
            mode: None,
            segment: segment.map(str::to_string),
            progress_source: None,
            sigma: None,
        };
        let steel = activity(
            1_772_323_200_000_000,
            ActivityKind::Material,
            "Hot rolled carbon steel beam",
            Some(0.5),
            "t",
            None,
            None,
        );
        assert_eq!(content_key(&steel, 0), "1e9f4da67cc7a5356f8de8f557b46f81");
        let cement = activity(
            1_772_323_200_000_000,
            ActivityKind::Transport,
            "Béton PRÊT",
            Some(1.0),
            "t",
            Some(35.0),
            None,
        );
        assert_eq!(
            content_key(&cement, 2),
            "b10672c5f84d05c057868a80fce49c10#2"
        );
        let progress = activity(
            -5,
            ActivityKind::Progress,
            "",
            Some(0.01),
            "m3",
            None,
            Some("foundation"),
        );
        assert_eq!(
            content_key(&progress, 0),
            "10cbd2b9e7486ebb6dd7645d475af131"
        );
    }

    /// The ingest before the bulk path, kept as the reference: a content key per row with
    /// occurrence numbers in batch order, each row recorded through [`Ledger::record`].
    fn ingest_row_by_row(
        ledger: &Ledger,
        site_id: &str,
        source: &str,
        batch: &[Activity],
    ) -> IngestSummary {
        let mut seen: HashMap<String, u32> = HashMap::new();
        let mut summary = IngestSummary::default();
        for activity in batch {
            let occurrence = seen.entry(content_key(activity, 0)).or_insert(0);
            let key = content_key(activity, *occurrence);
            *occurrence += 1;
            match ledger.record(site_id, source, &key, activity).unwrap() {
                true => summary.inserted += 1,
                false => summary.duplicates += 1,
            }
        }
        summary
    }

    /// A mixed batch: all kinds, empty fields, a non-ASCII item, an item in two spellings
    /// (one key: items are case-insensitive) and repeated identical rows; 64 × 4 + 41 rows so
    /// both the multi-row statements and the single-row remainder run.
    fn mixed_batch() -> Vec<Activity> {
        let kinds = [
            (
                ActivityKind::Material,
                "Hot rolled carbon steel beam",
                "t",
                None,
                None,
            ),
            (
                ActivityKind::Material,
                "HOT ROLLED carbon steel beam",
                "t",
                None,
                None,
            ),
            (
                ActivityKind::Transport,
                "Portland cement",
                "t",
                Some(35.0),
                None,
            ),
            (
                ActivityKind::Transport,
                "Portland cement",
                "kg",
                Some(12.0),
                None,
            ),
            (ActivityKind::Labour, "worker", "worker-h", None, None),
            (ActivityKind::Machinery, "excavator", "h", None, None),
            (ActivityKind::Energy, "Electricity", "kWh", None, None),
            (ActivityKind::Energy, "Electricity", "MWh", None, None),
            (ActivityKind::Progress, "", "m3", None, Some("foundation")),
            (ActivityKind::Material, "Béton prêt", "m3", None, None),
        ];
        (0..297)
            .map(|i: i64| {
                let (kind, item, unit, distance_km, segment) = kinds[(i % 10) as usize];
                // Every 7th row repeats the previous day's row exactly.
                let day = if i % 7 == 0 {
                    (i - 1).max(0) / 3
                } else {
                    i / 3
                };
                Activity {
                    time_us: 1_772_323_200_000_000 + day * 86_400_000_000,
                    kind,
                    item: item.to_string(),
                    quantity: (!unit.is_empty()).then_some(0.5 + (i % 5) as f64),
                    unit: unit.to_string(),
                    distance_km,
                    mode: (kind == ActivityKind::Transport).then(|| "road".to_string()),
                    segment: segment.map(str::to_string),
                    progress_source: (kind == ActivityKind::Progress)
                        .then_some(ProgressSource::Activity),
                    sigma: None,
                }
            })
            .chain(std::iter::repeat_n(
                Activity {
                    time_us: 1_772_323_200_000_000,
                    kind: ActivityKind::Energy,
                    item: "Electricity".into(),
                    quantity: Some(20.0),
                    unit: "kWh".into(),
                    distance_km: None,
                    mode: None,
                    segment: None,
                    progress_source: None,
                    sigma: None,
                },
                4,
            ))
            .collect()
    }

    fn report_of(ledger: &Ledger) -> crate::Report {
        let config = crate::Co2Config {
            transport_kg_per_t_km: Some(0.1),
            machinery: vec![crate::MachineKind {
                kind: "excavator".into(),
                fuel_rate_l_per_h: 18.0,
                fuel: "Diesel".into(),
            }],
            factors: vec![crate::FactorConfig {
                category: "Concrete".into(),
                item: "Béton prêt".into(),
                factor: 300.0,
                unit: "kgCO2e/m3".into(),
                transport_t: None,
                density_kg_per_m3: None,
            }],
            segments: vec![crate::SegmentConfig {
                id: "foundation".into(),
                design_t: Some(40.0),
                design_quantity: 200.0,
                design_unit: "m3".into(),
                ..crate::SegmentConfig::default()
            }],
            ..crate::Co2Config::default()
        };
        let lines = config.design_lines();
        crate::Report::build(ledger, &config, &lines, "s1", crate::PeriodSpec::days(7)).unwrap()
    }

    fn assert_same_report(a: &crate::Report, b: &crate::Report) {
        assert_eq!(a.periods.len(), b.periods.len());
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * x.abs().max(1.0);
        let rows = a
            .periods
            .iter()
            .map(|p| (p.start.as_str(), &p.eq26))
            .chain([("total", &a.eq26.total)]);
        let other = b
            .periods
            .iter()
            .map(|p| (p.start.as_str(), &p.eq26))
            .chain([("total", &b.eq26.total)]);
        for ((start_a, x), (start_b, y)) in rows.zip(other) {
            assert_eq!(start_a, start_b);
            for (u, v) in [
                (x.materials_t, y.materials_t),
                (x.transport_t, y.transport_t),
                (x.labour_t, y.labour_t),
                (x.machinery_t, y.machinery_t),
                (x.energy_t, y.energy_t),
                (x.total_t, y.total_t),
            ] {
                assert!(close(u, v), "period {start_a}: {x:?} vs {y:?}");
            }
        }
    }

    #[test]
    fn bulk_ingest_matches_row_by_row_recording() {
        let batch = mixed_batch();
        let reference = Ledger::open_in_memory().unwrap();
        let old = ingest_row_by_row(&reference, "s1", "csv", &batch);
        let mut bulk = Ledger::open_in_memory().unwrap();
        let new = bulk.ingest_activities("s1", "csv", &batch).unwrap();
        assert_eq!(new, old);
        assert_eq!(
            new.inserted as usize,
            batch.len(),
            "identical rows in one batch all count"
        );
        // Same entries: keys, sources, sites and activities (ids may differ in order).
        let strip = |ledger: &Ledger| {
            let mut entries: Vec<_> = ledger
                .entries("s1")
                .unwrap()
                .into_iter()
                .map(|e| (e.key, e.site_id, e.source, e.corrects, e.activity))
                .collect();
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            entries
        };
        assert_eq!(strip(&bulk), strip(&reference));
        let report = report_of(&bulk);
        assert!(
            report.eq26.total.total_t > 0.0
                && report.eq26.total.machinery_t > 0.0
                && report.eq26.total.transport_t > 0.0
        );
        assert_same_report(&report, &report_of(&reference));
        // Idempotent within the bulk path and across paths (ledger files written before the
        // bulk path keep deduplicating).
        let again = bulk.ingest_activities("s1", "csv", &batch).unwrap();
        assert_eq!(
            again,
            IngestSummary {
                inserted: 0,
                duplicates: batch.len() as u64
            }
        );
        assert_eq!(ingest_row_by_row(&bulk, "s1", "csv", &batch), again);
        let mut reference = reference;
        assert_eq!(
            reference.ingest_activities("s1", "csv", &batch).unwrap(),
            again
        );
        assert_eq!(bulk.count("s1").unwrap(), batch.len() as u64);
        assert_same_report(&report_of(&bulk), &report);
        // Another source or site is another key space.
        let other = bulk
            .ingest_activities("s1", "csv-2", &batch[..100])
            .unwrap();
        assert_eq!(other.inserted, 100);
    }

    #[test]
    fn bulk_ingest_hashing_on_threads_matches_row_by_row() {
        // Large enough for the threaded hashing; identical rows straddle the chunk borders.
        let batch: Vec<Activity> = (0..PARALLEL_HASH_MIN_ROWS as i64 + 3_001)
            .map(|i| Activity {
                time_us: (i / 3) * 1_000_000,
                kind: ActivityKind::Energy,
                item: "Electricity".into(),
                quantity: Some((i % 2) as f64),
                unit: "kWh".into(),
                distance_km: None,
                mode: None,
                segment: None,
                progress_source: None,
                sigma: None,
            })
            .collect();
        let reference = Ledger::open_in_memory().unwrap();
        let old = ingest_row_by_row(&reference, "s1", "csv", &batch);
        let mut bulk = Ledger::open_in_memory().unwrap();
        assert_eq!(bulk.ingest_activities("s1", "csv", &batch).unwrap(), old);
        let keys = |ledger: &Ledger| {
            let mut keys: Vec<String> = ledger
                .entries("s1")
                .unwrap()
                .into_iter()
                .map(|e| e.key)
                .collect();
            keys.sort();
            keys
        };
        let bulk_keys = keys(&bulk);
        assert!(
            bulk_keys.iter().any(|k| k.ends_with("#1")),
            "the batch has repeated rows"
        );
        assert_eq!(bulk_keys, keys(&reference));
        assert_eq!(
            bulk.ingest_activities("s1", "csv", &batch)
                .unwrap()
                .duplicates,
            batch.len() as u64
        );
    }

    #[test]
    fn bulk_ingest_of_an_overlapping_batch_adds_only_the_new_rows() {
        let batch = mixed_batch();
        let mut bulk = Ledger::open_in_memory().unwrap();
        let reference = Ledger::open_in_memory().unwrap();
        // The first 130 rows, then the whole batch: occurrence numbers are per batch, so the
        // overlap deduplicates exactly as recording row by row does.
        let first = bulk.ingest_activities("s1", "csv", &batch[..130]).unwrap();
        assert_eq!(
            first,
            ingest_row_by_row(&reference, "s1", "csv", &batch[..130])
        );
        let whole = bulk.ingest_activities("s1", "csv", &batch).unwrap();
        assert_eq!(whole, ingest_row_by_row(&reference, "s1", "csv", &batch));
        assert_eq!(whole.duplicates, 130);
        assert_eq!(bulk.count("s1").unwrap(), reference.count("s1").unwrap());
        assert_same_report(&report_of(&bulk), &report_of(&reference));
    }

    #[test]
    fn live_records_are_idempotent_by_key() {
        let ledger = Ledger::open_in_memory().unwrap();
        assert!(ledger.record_live(&live("labour/0", 60.0)).unwrap());
        assert!(!ledger.record_live(&live("labour/0", 60.0)).unwrap());
        assert!(ledger.record_live(&live("labour/1", 60.0)).unwrap());
        assert_eq!(ledger.count("s1").unwrap(), 2);
        assert_eq!(ledger.count("other").unwrap(), 0);
        let entries = ledger.entries("s1").unwrap();
        assert_eq!(entries[0].activity.unit, "worker-s");
    }

    #[test]
    fn same_rows_twice_count_once_but_identical_rows_in_one_batch_both_count() {
        let mut ledger = Ledger::open_in_memory().unwrap();
        let a = live("k", 1.0).activity();
        let batch = vec![a.clone(), a.clone()];
        let first = ledger.ingest_activities("s1", "csv", &batch).unwrap();
        assert_eq!(
            first,
            IngestSummary {
                inserted: 2,
                duplicates: 0
            }
        );
        let again = ledger.ingest_activities("s1", "csv", &batch).unwrap();
        assert_eq!(
            again,
            IngestSummary {
                inserted: 0,
                duplicates: 2
            }
        );
        assert_eq!(ledger.count("s1").unwrap(), 2);
    }

    #[test]
    fn corrections_supersede_and_are_append_only() {
        let ledger = Ledger::open_in_memory().unwrap();
        ledger.record_live(&live("a", 100.0)).unwrap();
        let original = ledger.entries("s1").unwrap()[0].id;
        let fixed = live("a-fix", 50.0).activity();
        let id = ledger
            .correct("s1", original, "host", "a-fix", &fixed)
            .unwrap()
            .unwrap();
        // Replaying the same correction is a no-op.
        assert_eq!(
            ledger
                .correct("s1", original, "host", "a-fix", &fixed)
                .unwrap(),
            None
        );
        // A second, different correction of the same entry must correct the correction.
        let err = ledger
            .correct("s1", original, "host", "a-fix2", &fixed)
            .unwrap_err();
        assert!(matches!(err, LedgerError::AlreadyCorrected { by, .. } if by == id));
        assert!(ledger.correct("s2", original, "host", "x", &fixed).is_err());
        let mut effective = Vec::new();
        ledger
            .for_each_effective("s1", |e| {
                effective.push(e);
                Ok(())
            })
            .unwrap();
        assert_eq!(effective.len(), 1);
        assert_eq!(effective[0].activity.quantity, Some(50.0));
        assert_eq!(effective[0].corrects, Some(original));
        assert_eq!(
            ledger.entries("s1").unwrap().len(),
            2,
            "the original stays in the trail"
        );
    }

    #[test]
    fn file_ledger_survives_reopen() {
        let dir = std::env::temp_dir().join(format!("co2-ledger-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ledger.db");
        let _ = std::fs::remove_file(&path);
        {
            let ledger = Ledger::open(&path).unwrap();
            ledger.record_live(&live("a", 1.0)).unwrap();
        }
        let ledger = Ledger::open(&path).unwrap();
        assert!(!ledger.record_live(&live("a", 1.0)).unwrap());
        assert_eq!(ledger.count("s1").unwrap(), 1);
        drop(ledger);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
