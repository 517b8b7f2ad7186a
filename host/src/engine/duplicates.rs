//! Stage 5b of fusion: one machine tracked twice. A big machine's views do not always meet
//! in one cluster (its box-centre rays miss each other by up to its half-size, and its
//! ground points spread along each view by its depth), so two or three tracks can follow
//! one machine side by side, metres apart, each fed by its own subset of views. The image
//! settles it: when, in every view of the set that sees them, both tracks fall inside one
//! and the same detection box (and inside no other), the views saw one object there. After
//! [`SHADOWED_SETS`] such sets in a row the younger track is dropped. Only tracks this set
//! updated, closer than [`MAX_DUPLICATE_DISTANCE_M`], are compared, and only in live sets.
//! Two machines side by side (an excavator loading a truck) are kept apart only by a view in
//! which each falls in a box of its own; where their boxes overlap a view says nothing, so a
//! truck visible only in overlapped views while both its track and the excavator's are fed
//! could still be dropped (not seen in any scenario; left).

use super::rays::SetRays;
use super::Engine;
use crate::snapshot::ObjectKind;
use nalgebra::Vector3;
use std::collections::HashMap;

/// Consecutive frame sets in which one box explains two machine tracks before the worse
/// explained one is dropped.
const SHADOWED_SETS: u32 = 3;
/// Views in one set that must show both tracks in one box.
const MIN_SHARED_VIEWS: usize = 2;
/// Two machine tracks farther apart than this are two machines whatever the boxes say (two
/// trucks queued along one camera's line), metres: one machine's duplicates were 2.5-3.6 m
/// apart on calm.
const MAX_DUPLICATE_DISTANCE_M: f64 = 5.0;
/// Height above the ground at which a machine track is projected into a view (the middle
/// of a 3 m machine), metres.
const PROJECT_AT_HEIGHT_M: f64 = 1.5;

/// What one view says about two tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    /// Both project inside one box and inside no other.
    OneBox,
    /// Each projects inside a box of its own.
    TwoBoxes,
    /// Outside the image, outside every box, or in overlapping boxes: says nothing.
    Silent,
}

/// The verdict of a view with machine boxes `boxes` (pixel-centre coordinates) on two
/// projections `a` and `b`.
fn verdict(boxes: &[[f64; 4]], a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Verdict {
    let inside = |p: (f64, f64)| -> Vec<usize> {
        (0..boxes.len())
            .filter(|&i| {
                let q = boxes[i];
                p.0 >= q[0] && p.0 <= q[2] && p.1 >= q[1] && p.1 <= q[3]
            })
            .collect()
    };
    let (Some(a), Some(b)) = (a, b) else {
        return Verdict::Silent;
    };
    match (inside(a).as_slice(), inside(b).as_slice()) {
        ([i], [j]) if i == j => Verdict::OneBox,
        ([i], [j]) if i != j => Verdict::TwoBoxes,
        _ => Verdict::Silent,
    }
}

impl Engine {
    /// Drops one of two machine tracks that the set's boxes show to be one machine (see the
    /// module docs); returns the dropped tracks.
    pub(super) fn drop_shadowed_machines(
        &mut self,
        rays: &SetRays,
        t_us: u64,
    ) -> Vec<crate::tracker::Track> {
        // Late sets (resends after an outage) hold boxes of the past, not of where the tracks
        // are now.
        if self.last_group_us.is_some_and(|l| t_us < l) {
            return Vec::new();
        }
        // Only tracks this set updated: a coasting track (a truck wholly hidden behind the
        // excavator loading it) has no view of its own to show, and that is not evidence that
        // it is the excavator.
        let machines: Vec<Candidate> = self
            .tracker
            .tracks
            .iter()
            .filter(|t| self.kind_of(&t.class) == ObjectKind::Machine && t.last_seen_us >= t_us)
            .map(|t| {
                let p = t.position();
                let z = self.params.ground_z_at(p.x, p.y) + PROJECT_AT_HEIGHT_M;
                Candidate {
                    id: t.id,
                    age: (t.first_seen_us, t.id),
                    at: Vector3::new(p.x, p.y, z),
                }
            })
            .collect();
        let mut shadowed: HashMap<(u64, u64), u32> = HashMap::new();
        let mut younger = Vec::new();
        for (ai, a) in machines.iter().enumerate() {
            for b in machines.iter().skip(ai + 1) {
                if (a.at - b.at).xy().norm() > MAX_DUPLICATE_DISTANCE_M {
                    continue;
                }
                let (mut one, mut two) = (0usize, 0usize);
                for v in &rays.machine_views {
                    match verdict(&v.boxes, v.geom.project(&a.at), v.geom.project(&b.at)) {
                        Verdict::OneBox => one += 1,
                        Verdict::TwoBoxes => two += 1,
                        Verdict::Silent => {}
                    }
                }
                let key = (a.id.min(b.id), a.id.max(b.id));
                if one >= MIN_SHARED_VIEWS && two == 0 {
                    let n = self.shadowed_sets.get(&key).copied().unwrap_or(0) + 1;
                    shadowed.insert(key, n);
                    if n >= SHADOWED_SETS {
                        // The older track keeps the machine (its id, history and zone state):
                        // with every view back in one cluster it converges on the machine.
                        younger.push(if a.age > b.age { a.id } else { b.id });
                    }
                }
            }
        }
        self.shadowed_sets = shadowed;
        younger.sort_unstable();
        younger.dedup();
        if self.debug_fixes {
            for id in &younger {
                eprintln!(
                    "SHADOWED t={t_us} track {id} dropped: one box explains it and an older track"
                );
            }
        }
        younger
            .into_iter()
            .filter_map(|id| self.tracker.remove(id))
            .collect()
    }
}

/// A machine track as the duplicate test sees it.
struct Candidate {
    id: u64,
    /// (first seen, id): the smaller is the older.
    age: (u64, u64),
    /// Where it is projected from: its ground position raised to a machine's middle.
    at: Vector3<f64>,
}

#[cfg(test)]
mod tests {
    use super::{verdict, Verdict};

    #[test]
    fn one_box_around_both_tracks_is_one_machine_and_two_boxes_are_two() {
        let boxes = [[100.0, 100.0, 300.0, 200.0], [400.0, 100.0, 500.0, 200.0]];
        assert_eq!(
            verdict(&boxes, Some((150.0, 150.0)), Some((250.0, 150.0))),
            Verdict::OneBox
        );
        assert_eq!(
            verdict(&boxes, Some((150.0, 150.0)), Some((450.0, 150.0))),
            Verdict::TwoBoxes
        );
        // Outside every box, or out of the image: no evidence either way.
        assert_eq!(
            verdict(&boxes, Some((150.0, 150.0)), Some((350.0, 150.0))),
            Verdict::Silent
        );
        assert_eq!(verdict(&boxes, Some((150.0, 150.0)), None), Verdict::Silent);
    }

    #[test]
    fn overlapping_boxes_say_nothing() {
        // An excavator loading a truck: their boxes overlap; a track inside both is not
        // evidence that the two tracks are one machine.
        let boxes = [[100.0, 100.0, 300.0, 200.0], [250.0, 90.0, 450.0, 210.0]];
        assert_eq!(
            verdict(&boxes, Some((150.0, 150.0)), Some((280.0, 150.0))),
            Verdict::Silent
        );
    }
}
