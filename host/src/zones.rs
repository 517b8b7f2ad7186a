//! Zone events: entry, exit and dwell per track against the site's 3D zones, plus alerts
//! for workers in danger zones and anything listed entering a no-go zone.

use crate::snapshot::{AlertKind, ObjectKind, ZoneEvent, ZoneEventKind};
use site::zones::{Zone, ZoneKind};
use std::collections::BTreeMap;

/// An alert the zone monitor wants raised: (kind, dedup key, message, track id, position).
pub type ZoneAlert = (AlertKind, String, String, u64, [f64; 3]);

/// Tracks which track is in which zone since when.
#[derive(Debug, Clone, Default)]
pub struct ZoneMonitor {
    zones: Vec<Zone>,
    dwell_event_s: f64,
    /// (zone index, track id) → (entry time µs, dwell events raised).
    inside: BTreeMap<(usize, u64), (u64, u32)>,
}

impl ZoneMonitor {
    /// A monitor over the configured zones.
    pub fn new(zones: Vec<Zone>, dwell_event_s: f64) -> Self {
        Self {
            zones,
            dwell_event_s: dwell_event_s.max(1.0),
            inside: BTreeMap::new(),
        }
    }

    /// The zones.
    pub fn zones(&self) -> &[Zone] {
        &self.zones
    }

    /// Updates with one track position; returns events and alerts.
    pub fn observe(
        &mut self,
        time_us: u64,
        track_id: u64,
        class: &str,
        kind: ObjectKind,
        point_in_site: [f64; 3],
    ) -> (Vec<ZoneEvent>, Vec<ZoneAlert>) {
        let mut events = Vec::new();
        let mut alerts = Vec::new();
        for (zi, zone) in self.zones.iter().enumerate() {
            if !zone.applies_to(class) {
                continue;
            }
            // Ground points sit at z = ground: test a point a little above so that a zone
            // starting at the ground contains a standing object.
            let probe = [point_in_site[0], point_in_site[1], point_in_site[2] + 0.05];
            let now_inside = zone.shape.contains(probe);
            let key = (zi, track_id);
            match (self.inside.get_mut(&key), now_inside) {
                (None, true) => {
                    self.inside.insert(key, (time_us, 0));
                    events.push(ZoneEvent {
                        time_us,
                        zone: zone.name.clone(),
                        track_id,
                        class: class.into(),
                        kind: ZoneEventKind::Entry,
                        dwell_s: 0.0,
                    });
                    let alert = match zone.kind {
                        ZoneKind::Danger if kind == ObjectKind::Worker => {
                            Some(AlertKind::DangerZone)
                        }
                        ZoneKind::NoGo => Some(AlertKind::NoGoZone),
                        _ => None,
                    };
                    if let Some(a) = alert {
                        alerts.push((
                            a,
                            format!("zone:{}:{}", zone.name, track_id),
                            format!(
                                "{class} #{track_id} entered {:?} zone '{}'",
                                zone.kind, zone.name
                            ),
                            track_id,
                            point_in_site,
                        ));
                    }
                }
                (Some(&mut (since, ref mut n)), true) => {
                    let dwell_s = time_us.saturating_sub(since) as f64 / 1e6;
                    if dwell_s >= self.dwell_event_s * (*n + 1) as f64 {
                        *n += 1;
                        events.push(ZoneEvent {
                            time_us,
                            zone: zone.name.clone(),
                            track_id,
                            class: class.into(),
                            kind: ZoneEventKind::Dwell,
                            dwell_s,
                        });
                    }
                }
                (Some(&mut (since, _)), false) => {
                    let dwell_s = time_us.saturating_sub(since) as f64 / 1e6;
                    self.inside.remove(&key);
                    events.push(ZoneEvent {
                        time_us,
                        zone: zone.name.clone(),
                        track_id,
                        class: class.into(),
                        kind: ZoneEventKind::Exit,
                        dwell_s,
                    });
                }
                (None, false) => {}
            }
        }
        (events, alerts)
    }

    /// A track died: exits for every zone it was in.
    pub fn forget(&mut self, time_us: u64, track_id: u64, class: &str) -> Vec<ZoneEvent> {
        let keys: Vec<(usize, u64)> = self
            .inside
            .keys()
            .copied()
            .filter(|k| k.1 == track_id)
            .collect();
        keys.into_iter()
            .filter_map(|k| {
                let (since, _) = self.inside.remove(&k)?;
                Some(ZoneEvent {
                    time_us,
                    zone: self.zones[k.0].name.clone(),
                    track_id,
                    class: class.into(),
                    kind: ZoneEventKind::Exit,
                    dwell_s: time_us.saturating_sub(since) as f64 / 1e6,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use site::zones::ZoneShape;

    #[test]
    fn entry_dwell_exit_and_danger_alert_for_workers_only() {
        let zone = Zone {
            name: "T1".into(),
            kind: ZoneKind::Danger,
            classes: vec![],
            shape: ZoneShape::Box {
                min_m: [0.0, 0.0, 0.0],
                max_m: [2.0, 2.0, 3.0],
            },
        };
        let mut m = ZoneMonitor::new(vec![zone], 1.0);
        let (e, a) = m.observe(0, 7, "worker", ObjectKind::Worker, [-1.0, 1.0, 0.0]);
        assert!(e.is_empty() && a.is_empty());
        let (e, a) = m.observe(1_000, 7, "worker", ObjectKind::Worker, [1.0, 1.0, 0.0]);
        assert_eq!(e[0].kind, ZoneEventKind::Entry);
        assert_eq!(a[0].0, AlertKind::DangerZone);
        let (e, _) = m.observe(1_500_000, 7, "worker", ObjectKind::Worker, [1.0, 1.2, 0.0]);
        assert_eq!(e[0].kind, ZoneEventKind::Dwell);
        let (e, _) = m.observe(2_000_000, 7, "worker", ObjectKind::Worker, [3.0, 1.2, 0.0]);
        assert_eq!(e[0].kind, ZoneEventKind::Exit);
        let (_, a) = m.observe(3_000_000, 8, "truck", ObjectKind::Machine, [1.0, 1.0, 0.0]);
        assert!(a.is_empty());
    }
}
