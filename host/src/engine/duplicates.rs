//! Stage 5b of fusion: one machine tracked twice. A big machine's views do not always meet
//! in one cluster (its box-centre rays miss each other by up to its half-size, and its
//! ground points spread along each view by its depth), so two or three tracks can follow
//! one machine side by side, metres apart, each fed by its own subset of views. The image
//! settles it: when, in every view of the set that sees them, both tracks fall inside one
//! and the same detection box (and inside no other), the views saw one object there. After
//! [`SHADOWED_SETS`] such sets in a row the track the boxes explain worse is dropped. Two
//! machines working side by side (an excavator loading a truck) have boxes of their own in
//! at least one view, which resets the count.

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

/// How far `p` lies from the centre of box `q`, in half-widths and half-heights (0 at the
/// centre, 1 on the edge).
fn off_centre(q: &[f64; 4], p: (f64, f64)) -> f64 {
    let hw = ((q[2] - q[0]) / 2.0).max(1.0);
    let hh = ((q[3] - q[1]) / 2.0).max(1.0);
    (((p.0 - (q[0] + q[2]) / 2.0) / hw).powi(2) + ((p.1 - (q[1] + q[3]) / 2.0) / hh).powi(2)).sqrt()
}

impl Engine {
    /// Drops one of two machine tracks that the set's boxes show to be one machine (see the
    /// module docs); returns the dropped tracks.
    pub(super) fn drop_shadowed_machines(
        &mut self,
        rays: &SetRays,
        t_us: u64,
    ) -> Vec<crate::tracker::Track> {
        let machines: Vec<(u64, Vector3<f64>)> = self
            .tracker
            .tracks
            .iter()
            .filter(|t| self.kind_of(&t.class) == ObjectKind::Machine)
            .map(|t| {
                let p = t.position();
                let z = self.params.ground_z_at(p.x, p.y) + PROJECT_AT_HEIGHT_M;
                (t.id, Vector3::new(p.x, p.y, z))
            })
            .collect();
        let mut shadowed: HashMap<(u64, u64), u32> = HashMap::new();
        let mut worse = Vec::new();
        for (ai, (a, pa)) in machines.iter().enumerate() {
            for (b, pb) in machines.iter().skip(ai + 1) {
                let (mut one, mut two) = (0usize, 0usize);
                // Summed off-centre distance of each track in the shared boxes.
                let (mut off_a, mut off_b) = (0.0, 0.0);
                for v in &rays.machine_views {
                    let qa = v.geom.project(pa);
                    let qb = v.geom.project(pb);
                    match verdict(&v.boxes, qa, qb) {
                        Verdict::OneBox => {
                            one += 1;
                            if let (Some(qa), Some(qb)) = (qa, qb) {
                                let inside = |p: (f64, f64), q: &[f64; 4]| {
                                    p.0 >= q[0] && p.0 <= q[2] && p.1 >= q[1] && p.1 <= q[3]
                                };
                                if let Some(q) = v.boxes.iter().find(|q| inside(qa, q)) {
                                    off_a += off_centre(q, qa);
                                    off_b += off_centre(q, qb);
                                }
                            }
                        }
                        Verdict::TwoBoxes => two += 1,
                        Verdict::Silent => {}
                    }
                }
                let key = (*a.min(b), *a.max(b));
                if one >= MIN_SHARED_VIEWS && two == 0 {
                    let n = self.shadowed_sets.get(&key).copied().unwrap_or(0) + 1;
                    shadowed.insert(key, n);
                    if n >= SHADOWED_SETS {
                        worse.push(if off_a > off_b { *a } else { *b });
                    }
                }
            }
        }
        self.shadowed_sets = shadowed;
        if self.debug_fixes {
            for id in &worse {
                eprintln!(
                    "SHADOWED t={t_us} track {id} dropped: one box explains it and another track"
                );
            }
        }
        worse.sort_unstable();
        worse.dedup();
        worse
            .into_iter()
            .filter_map(|id| self.tracker.remove(id))
            .collect()
    }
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
