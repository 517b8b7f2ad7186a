//! Retention of what the host keeps about people and places (`[host.retention]`): track
//! history and alert rows in SQLite, MCAP recordings in the recording folder. A schedule
//! ([`Retention::tick`], driven by the host clock so tests inject time) deletes rows older
//! than their limit by time (through the store's time index), rotates the recording file and
//! deletes recordings whose end time is past their limit. The delivery journal prunes itself
//! (`journal_retention_h`); the inventory (equipment, no people) is not aged out.

use crate::record::{self, RecordError, Recorder, SharedRecorder};
use crate::store::{Deleted, Store, StoreError};
use protocol::time::SharedClock;
use site::zones::RetentionSettings;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Errors of retention.
#[derive(Debug, thiserror::Error)]
pub enum RetentionError {
    /// A `[host.retention]` value is not a positive number.
    #[error("{file}: [host.retention] {field} = {value}: must be a positive number")]
    Setting {
        /// The site file.
        file: PathBuf,
        /// The field.
        field: &'static str,
        /// What it holds.
        value: f64,
    },
    /// The database could not be opened or pruned.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A recording could not be rotated or deleted.
    #[error(transparent)]
    Record(#[from] RecordError),
}

/// The limits, checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetentionPolicy {
    /// Track history rows older than this are deleted.
    pub track_history: Duration,
    /// Alert rows older than this are deleted.
    pub alerts: Duration,
    /// Recordings that ended longer ago than this are deleted.
    pub recordings: Duration,
    /// A new recording file is started this often.
    pub record_rotate: Duration,
    /// Deletion runs this often.
    pub check_period: Duration,
}

impl RetentionPolicy {
    /// The policy of `[host.retention]` in `file` (named in errors).
    pub fn from_settings(s: &RetentionSettings, file: &Path) -> Result<Self, RetentionError> {
        let dur = |field: &'static str, value: f64, unit_s: f64| {
            if value.is_finite() && value > 0.0 && value * unit_s < 1e12 {
                Ok(Duration::from_secs_f64(value * unit_s))
            } else {
                Err(RetentionError::Setting {
                    file: file.to_path_buf(),
                    field,
                    value,
                })
            }
        };
        Ok(Self {
            track_history: dur("track_history_h", s.track_history_h, 3600.0)?,
            alerts: dur("alerts_h", s.alerts_h, 3600.0)?,
            recordings: dur("recordings_h", s.recordings_h, 3600.0)?,
            record_rotate: dur("record_rotate_min", s.record_rotate_min, 60.0)?,
            check_period: dur("check_period_min", s.check_period_min, 60.0)?,
        })
    }
}

/// What one retention pass did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RetentionReport {
    /// When it ran (host clock, UTC µs).
    pub time_us: u64,
    /// Rows deleted from the database (zero when the state is in memory).
    pub deleted: Deleted,
    /// Recording files deleted.
    pub recordings_deleted: Vec<PathBuf>,
    /// Why rotating the recording failed at this tick, if it did (deletion ran anyway).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rotation_error: Option<String>,
}

/// A recording folder: the file being written rotates every `record_rotate`.
#[derive(Debug, Clone)]
pub struct RecordingDir {
    /// The folder.
    pub dir: PathBuf,
    /// The recorder the host writes to.
    pub recorder: SharedRecorder,
    /// Site origin (lat, lon deg; alt m) for new files.
    pub origin: (f64, f64, f64),
}

impl RecordingDir {
    /// Creates the folder (if needed) and its first file, named for `now_us`.
    pub fn create(
        dir: &Path,
        origin: (f64, f64, f64),
        now_us: u64,
    ) -> Result<Self, RetentionError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordError::Dir {
            path: dir.to_path_buf(),
            source,
        })?;
        let rec = Recorder::create(&dir.join(record::recording_file_name(now_us)), origin)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            recorder: SharedRecorder::new(rec),
            origin,
        })
    }
}

#[derive(Debug, Default)]
struct Schedule {
    last_prune_us: Option<u64>,
    file_started_us: Option<u64>,
    last: Option<RetentionReport>,
}

/// The retention schedule of one host.
#[derive(Debug)]
pub struct Retention {
    policy: RetentionPolicy,
    db: Option<PathBuf>,
    site_id: String,
    recordings: Option<RecordingDir>,
    clock: SharedClock,
    schedule: Mutex<Schedule>,
}

fn us(d: Duration) -> u64 {
    d.as_micros().min(u128::from(u64::MAX)) as u64
}

impl Retention {
    /// A schedule over the host database `db` (`None`: in memory, nothing to delete there)
    /// and the recording folder, on the host clock. A recording folder's current file counts
    /// as started now.
    pub fn new(
        policy: RetentionPolicy,
        db: Option<PathBuf>,
        site_id: &str,
        recordings: Option<RecordingDir>,
        clock: SharedClock,
    ) -> Self {
        let started = recordings.as_ref().map(|_| clock.now_us());
        Self {
            policy,
            db,
            site_id: site_id.to_string(),
            recordings,
            clock,
            schedule: Mutex::new(Schedule {
                file_started_us: started,
                ..Default::default()
            }),
        }
    }

    /// The policy in force.
    pub fn policy(&self) -> RetentionPolicy {
        self.policy
    }

    /// The last pass, if any ran.
    pub fn last(&self) -> Option<RetentionReport> {
        self.lock().last.clone()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Schedule> {
        self.schedule.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Does what is due at the host clock's now: rotates the recording file when it is
    /// `record_rotate` old, deletes when `check_period` passed since the last pass (or none
    /// ran). Returns the pass when one ran. A failed rotation (disk full, folder gone) does
    /// not stop the deletion: the pass runs and carries the rotation error in
    /// [`RetentionReport::rotation_error`]; with no pass due the rotation error is returned.
    pub fn tick(&self) -> Result<Option<RetentionReport>, RetentionError> {
        let now = self.clock.now_us();
        let rotation = self.rotate_if_due(now);
        if let Err(e) = &rotation {
            tracing::warn!(error = %e, "recording rotation failed; retention deletion runs anyway");
        }
        let due = self
            .lock()
            .last_prune_us
            .is_none_or(|t| now.saturating_sub(t) >= us(self.policy.check_period));
        if !due {
            return rotation.map(|()| None);
        }
        let mut report = self.run_now()?;
        if let Err(e) = rotation {
            report.rotation_error = Some(e.to_string());
            self.lock().last = Some(report.clone());
        }
        Ok(Some(report))
    }

    fn rotate_if_due(&self, now: u64) -> Result<(), RetentionError> {
        let Some(rec) = &self.recordings else {
            return Ok(());
        };
        let started = self.lock().file_started_us.unwrap_or(now);
        if now.saturating_sub(started) >= us(self.policy.record_rotate) {
            let next =
                Recorder::create(&rec.dir.join(record::recording_file_name(now)), rec.origin)?;
            self.lock().file_started_us = Some(now);
            if let Some(done) = rec.recorder.rotate(next)? {
                tracing::info!(file = %done.display(), "recording finished (rotation)");
            }
        }
        Ok(())
    }

    /// Deletes now whatever is past its limit (the schedule's pass, also the admin route).
    pub fn run_now(&self) -> Result<RetentionReport, RetentionError> {
        let now = self.clock.now_us();
        let p = self.policy;
        let deleted = match &self.db {
            Some(db) => Store::open(Some(db), &self.site_id)?.delete_older(
                now.saturating_sub(us(p.track_history)),
                now.saturating_sub(us(p.alerts)),
            )?,
            None => Deleted::default(),
        };
        let recordings_deleted = match &self.recordings {
            Some(rec) => {
                let before =
                    UNIX_EPOCH + Duration::from_micros(now.saturating_sub(us(p.recordings)));
                record::delete_old_recordings(&rec.dir, before, rec.recorder.path().as_deref())?
            }
            None => Vec::new(),
        };
        let report = RetentionReport {
            time_us: now,
            deleted,
            recordings_deleted,
            rotation_error: None,
        };
        let mut s = self.lock();
        s.last_prune_us = Some(now);
        s.last = Some(report.clone());
        Ok(report)
    }

    /// Runs [`Retention::tick`] every `poll` (real time) until `stop` resolves; errors are
    /// logged and retried at the next poll.
    pub async fn run(
        self: std::sync::Arc<Self>,
        poll: Duration,
        stop: impl std::future::Future<Output = ()>,
    ) {
        let mut interval = tokio::time::interval(poll);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => return,
                _ = interval.tick() => {}
            }
            let me = self.clone();
            match tokio::task::spawn_blocking(move || me.tick()).await {
                Ok(Ok(Some(r))) => {
                    if r.deleted != Deleted::default() || !r.recordings_deleted.is_empty() {
                        tracing::info!(
                            track_history = r.deleted.track_history,
                            alerts = r.deleted.alerts,
                            recordings = r.recordings_deleted.len(),
                            "retention deleted old records"
                        );
                    }
                }
                Ok(Ok(None)) => {}
                Ok(Err(e)) => tracing::warn!(error = %e, "retention pass failed"),
                Err(e) => tracing::warn!(error = %e, "retention task panicked"),
            }
        }
    }
}

/// The end time a file's modification time stands for, as UTC µs (for messages and tests).
pub fn system_time_us(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).map(us).unwrap_or(0)
}
