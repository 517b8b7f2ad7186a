//! SQLite state: last acked seq per device (so a reconnecting box resumes), downsampled
//! track history, inventory and alerts. Every row carries the site id; rows are keyed
//! idempotently ((site, device) for acks, (site, track, time) for history, (site, item) for
//! inventory, (site, alert key, time) for alerts) so a replay writes nothing twice. Times are
//! UTC microseconds.

use crate::snapshot::{Alert, InventoryItem, TrackView};
use rusqlite::{params, Connection};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Errors of the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database could not be opened or created.
    #[error("opening SQLite database {path}: {source}")]
    Open {
        path: PathBuf,
        #[source]
        source: rusqlite::Error,
    },
    /// A statement failed.
    #[error("SQLite {what}: {source}")]
    Sql {
        what: &'static str,
        #[source]
        source: rusqlite::Error,
    },
}

fn sql(what: &'static str) -> impl FnOnce(rusqlite::Error) -> StoreError {
    move |source| StoreError::Sql { what, source }
}

/// The host database.
#[derive(Debug)]
pub struct Store {
    conn: Connection,
    site_id: String,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS acks (
  site TEXT NOT NULL, device INTEGER NOT NULL, last_seq INTEGER NOT NULL, updated_us INTEGER NOT NULL,
  PRIMARY KEY (site, device));
CREATE TABLE IF NOT EXISTS track_history (
  site TEXT NOT NULL, track_id INTEGER NOT NULL, time_us INTEGER NOT NULL, class TEXT NOT NULL,
  x_m REAL NOT NULL, y_m REAL NOT NULL, z_m REAL NOT NULL, vx_m_per_s REAL NOT NULL, vy_m_per_s REAL NOT NULL,
  vz_m_per_s REAL NOT NULL, views INTEGER NOT NULL,
  PRIMARY KEY (site, track_id, time_us));
CREATE TABLE IF NOT EXISTS inventory (
  site TEXT NOT NULL, item_id INTEGER NOT NULL, class TEXT NOT NULL,
  x_m REAL NOT NULL, y_m REAL NOT NULL, z_m REAL NOT NULL, height_m REAL,
  lat_deg REAL NOT NULL, lon_deg REAL NOT NULL, alt_m REAL NOT NULL,
  fixes_kept INTEGER NOT NULL, fixes_total INTEGER NOT NULL, first_seen_us INTEGER NOT NULL, last_seen_us INTEGER NOT NULL,
  PRIMARY KEY (site, item_id));
CREATE TABLE IF NOT EXISTS alerts (
  site TEXT NOT NULL, alert_key TEXT NOT NULL, time_us INTEGER NOT NULL, kind TEXT NOT NULL, message TEXT NOT NULL,
  device INTEGER, track_id INTEGER, x_m REAL, y_m REAL, z_m REAL, temperature_c REAL,
  PRIMARY KEY (site, alert_key, time_us));
";

impl Store {
    /// Opens (creating if needed) the database at `path`; `None` is an in-memory database.
    pub fn open(path: Option<&Path>, site_id: &str) -> Result<Self, StoreError> {
        let conn = match path {
            Some(p) => Connection::open(p).map_err(|source| StoreError::Open {
                path: p.to_path_buf(),
                source,
            })?,
            None => Connection::open_in_memory().map_err(|source| StoreError::Open {
                path: ":memory:".into(),
                source,
            })?,
        };
        conn.execute_batch("PRAGMA journal_mode=WAL; PRAGMA synchronous=NORMAL;")
            .map_err(sql("pragmas"))?;
        conn.execute_batch(SCHEMA).map_err(sql("schema"))?;
        Ok(Self {
            conn,
            site_id: site_id.to_string(),
        })
    }

    /// Last acked seq per device of this site.
    pub fn last_acked(&self) -> Result<BTreeMap<u16, u32>, StoreError> {
        let mut stmt = self
            .conn
            .prepare("SELECT device, last_seq FROM acks WHERE site = ?1")
            .map_err(sql("read acks"))?;
        let rows = stmt
            .query_map(params![self.site_id], |r| {
                Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?))
            })
            .map_err(sql("read acks"))?;
        let mut out = BTreeMap::new();
        for row in rows {
            let (d, s) = row.map_err(sql("read acks"))?;
            if let (Ok(d), Ok(s)) = (u16::try_from(d), u32::try_from(s)) {
                out.insert(d, s);
            }
        }
        Ok(out)
    }

    /// Writes one batch in a transaction: acks, history rows, inventory, new alerts.
    pub fn write_batch(
        &mut self,
        time_us: u64,
        acks: &BTreeMap<u16, u32>,
        history: &[TrackView],
        inventory: &[InventoryItem],
        alerts: &[Alert],
    ) -> Result<(), StoreError> {
        let site = self.site_id.clone();
        let tx = self.conn.transaction().map_err(sql("begin"))?;
        {
            let mut s = tx
                .prepare_cached("INSERT INTO acks (site, device, last_seq, updated_us) VALUES (?1, ?2, ?3, ?4) ON CONFLICT(site, device) DO UPDATE SET last_seq = excluded.last_seq, updated_us = excluded.updated_us")
                .map_err(sql("prepare acks"))?;
            for (d, seq) in acks {
                s.execute(params![site, *d as i64, *seq as i64, time_us as i64])
                    .map_err(sql("write ack"))?;
            }
            let mut s = tx
                .prepare_cached("INSERT OR IGNORE INTO track_history VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)")
                .map_err(sql("prepare history"))?;
            for t in history {
                s.execute(params![
                    site,
                    t.id as i64,
                    t.last_seen_us as i64,
                    t.class,
                    t.position_m[0],
                    t.position_m[1],
                    t.position_m[2],
                    t.velocity_m_per_s[0],
                    t.velocity_m_per_s[1],
                    t.velocity_m_per_s[2],
                    t.views as i64
                ])
                .map_err(sql("write history"))?;
            }
            let mut s = tx
                .prepare_cached("INSERT OR REPLACE INTO inventory VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)")
                .map_err(sql("prepare inventory"))?;
            for i in inventory {
                s.execute(params![
                    site,
                    i.id as i64,
                    i.class,
                    i.position_m[0],
                    i.position_m[1],
                    i.position_m[2],
                    i.height_m,
                    i.lat_deg,
                    i.lon_deg,
                    i.alt_m,
                    i.fixes_kept as i64,
                    i.fixes_total as i64,
                    i.first_seen_us as i64,
                    i.last_seen_us as i64
                ])
                .map_err(sql("write inventory"))?;
            }
            let mut s = tx
                .prepare_cached("INSERT OR IGNORE INTO alerts VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)")
                .map_err(sql("prepare alerts"))?;
            for a in alerts {
                let kind = serde_json::to_value(a.kind)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default();
                s.execute(params![
                    site,
                    a.key,
                    a.time_us as i64,
                    kind,
                    a.message,
                    a.device.map(|d| d as i64),
                    a.track_id.map(|t| t as i64),
                    a.position_m.map(|p| p[0]),
                    a.position_m.map(|p| p[1]),
                    a.position_m.map(|p| p[2]),
                    a.temperature_c
                ])
                .map_err(sql("write alert"))?;
            }
        }
        tx.commit().map_err(sql("commit"))
    }

    /// Rows in a table of this site (for tests and reports).
    pub fn count(&self, table: &str) -> Result<u64, StoreError> {
        let table = match table {
            "acks" | "track_history" | "inventory" | "alerts" => table,
            _ => return Ok(0),
        };
        self.conn
            .query_row(
                &format!("SELECT COUNT(*) FROM {table} WHERE site = ?1"),
                params![self.site_id],
                |r| r.get::<_, i64>(0),
            )
            .map(|n| n.max(0) as u64)
            .map_err(sql("count"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn acks_persist_and_writes_are_idempotent() {
        let dir = std::env::temp_dir().join(format!("host-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.db");
        let _ = std::fs::remove_file(&path);
        {
            let mut s = Store::open(Some(&path), "site-a").unwrap();
            let acks = BTreeMap::from([(3u16, 41u32)]);
            let t = TrackView {
                id: 1,
                class: "worker".into(),
                kind: crate::snapshot::ObjectKind::Worker,
                position_m: [1.0, 2.0, 0.0],
                velocity_m_per_s: [0.0; 3],
                position_cov_m2: [[0.0; 3]; 3],
                first_seen_us: 1,
                last_seen_us: 5,
                hits: 3,
                confirmed: true,
                views: 2,
                lost: false,
                operating: None,
            };
            s.write_batch(10, &acks, std::slice::from_ref(&t), &[], &[])
                .unwrap();
            s.write_batch(11, &acks, &[t], &[], &[]).unwrap();
            assert_eq!(s.count("track_history").unwrap(), 1);
        }
        let s = Store::open(Some(&path), "site-a").unwrap();
        assert_eq!(s.last_acked().unwrap().get(&3), Some(&41));
        let other = Store::open(Some(&path), "site-b").unwrap();
        assert!(other.last_acked().unwrap().is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
